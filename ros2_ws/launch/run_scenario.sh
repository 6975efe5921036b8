#!/usr/bin/env bash
# Start one lane-change scenario of the networked simulator, every node its own process (--compose: each vehicle's
# dynamics and driver one), record it, wait for the run to end, stop every process started here, exit with its status:
#   0 lane change completed, 10 collision, 11 time limit, 12 a vehicle left the road (off_road),
#   20 a fault: a participant was killed, crashed or stopped answering (summary.json names the node),
#   21 the run ended, but an observer (mcap_recorder, rerun_bridge) failed: the bag or live view stops there,
#   2 a node could not start (bad parameter, missing or mismatched policy file), 64 bad usage.
#
#   ros2_ws/launch/run_scenario.sh --lkv sdp|idm --lcv sdp|gt --seed 7 --out bags/run7
#   ros2_ws/launch/run_scenario.sh --scene commonroad_ngsim/USA_US101-22_1_T-1.xml:645@4.5s --out bags/scene
#
# DIR (--out) becomes a rosbag2 bag folder (metadata.yaml and DIR_0.mcap, written by mcap_recorder)
# holding also the run's summary.json, its Rerun recording run.rrd, clock_stats.json and logs/.
# Nodes run as the executables `ros2 run lane_change_sim <exe>` runs on a full ROS 2 install (after colcon build
# and sourcing; started directly), else as the same executables from the pip install (PATH or ./.venv/bin).
# Discovery stays on this machine (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST) unless --network is given;
# ROS_DOMAIN_ID is taken from the environment; unset, the run picks one of its own (100-199) and says so.
set -u

# the whole script is one function, read before it runs: editing the file cannot change a run under way
main() {

usage() {
  sed -n '2,12p' "$0" | sed 's/^# \{0,1\}//'
  cat <<'EOF'
options:
  --lkv sdp|idm|human      the LKV's decision-maker (default sdp); or a peer run by its library (peer_driver):
                           sumo:lc2013, sumo:sl2015, highway:idm, with @key=value parameters
  --lcv sdp|gt|human       the LCV's decision-maker (default sdp); human: a person drives it (real time); or a
                           peer: sumo:lc2013, sumo:sl2015, highway:mobil
  --input keyboard|joystick  how the person drives (default keyboard: teleop_keyboard in this terminal;
                           joystick: teleop_joystick on /joy, fed by joy_publisher unless --no-joy-publisher)
  --no-joy-publisher       /joy comes from elsewhere (the ROS joy driver: ros2 run joy joy_node)
  --lkv-policy P           SDP policy for the LKV: a .npz file, a character (aggressive, conservative) or a
                           zoo selector ZOO@alpha_agg=0.01 (a policy of policy-tools sweep --out ZOO)
  --lcv-policy P           SDP policy for the LCV (the same forms; ZOO@beta_agg=...)
  --seed N                 initial conditions and sensing noise (default 0)
  --condition C            nominal (default) or harsh
  --scene KEY              a real scene instead of Table I: both vehicles start where the people were, among the
                           other recorded vehicles (traffic_player, /traffic/<name>/odom); KEY as `policy-tools
                           scenes` prints it (relative to $LANE_CHANGE_DATA or ../shared/data, or a path)
  --background log|idm     --scene: the others replayed from the log (default) or reactive (IDM)
  --no-safe-distance       --scene: the models do not keep a safe distance to the vehicle ahead (on by default)
  --out DIR                the run's bag folder, which must not exist yet (default bags/LKV-LCV-SEED-TIME)
  --no-record              do not record (no bag, no run.rrd)
  --no-rrd                 record, but do not convert the bag to run.rrd
  --rerun SINK             also show the run live in Rerun: spawn (native viewer), serve (web viewer on
                           http://127.0.0.1:9090), connect (to a running viewer) or save (DIR/live.rrd)
  --duration S             time limit, s (default 20)
  --dt S                   simulation step, s (default 0.05)
  --decision-dt S          decision period, s (default 0.1)
  --vehicle-model M        point_mass (default), ks or st
  --human-vehicle-model M  the model of a vehicle a person drives: ks (default: a steered car), st or point_mass
  --realtime [SPEED]       pace the clock to the wall clock (default lockstep; with a human driver, 1.0)
  --network                discover peers on the network (sets ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET) and use
                           config/fastdds_network.xml (reliable samples resent after 50 ms, for lossy links)
  --start-delay S          hold step 0 for S wall seconds once every participant has answered it, so that other
                           programs' subscribers are discovered (default 1; 2 with --network); the recorder and
                           the viewer are waited for anyway
  --only GROUPS            start only some of: lkv (its dynamics and driver), lcv, core (clock and
                           supervisor), comma-separated; e.g. one host runs --only lkv, the other --only core,lcv
  --compose                each vehicle's dynamics and its driver in one process (`simulator`, as each of the
                           paper's simulators hosts a car and its driver): the same nodes and topics, two
                           processes fewer, a faster lockstep; a crash of either node ends both (not for human)
EOF
}

LKV=sdp; LCV=sdp; LKV_POLICY=""; LCV_POLICY=""; SEED=0; CONDITION=nominal; OUT=""; DURATION=20.0
DT=0.05; DECISION_DT=0.1; MODEL=point_mass; HUMAN_MODEL=ks; MODE=lockstep; SPEED=1.0; ONLY=all; START_DELAY=
RECORD=1; RRD=1; RERUN=""; COMPOSE=0; ARGS="$*"; INPUT=keyboard; JOY_PUBLISHER=1; SCENE=""; BACKGROUND=log; SAFE_DISTANCE=true
while [ $# -gt 0 ]; do
  case "$1" in  # an option that takes a value must have one (not the next option)
    --lkv|--lcv|--lkv-policy|--lcv-policy|--seed|--condition|--out|--duration|--dt|--decision-dt|--vehicle-model|\
    --human-vehicle-model|--only|--start-delay|--input|--rerun|--scene|--background)
      if [ $# -lt 2 ] || [[ "$2" == --* ]]; then
        echo "run_scenario.sh: $1 needs a value (see --help)" >&2; exit 64
      fi ;;
  esac
  case "$1" in
    --lkv) LKV="$2"; shift 2 ;;
    --lcv) LCV="$2"; shift 2 ;;
    --lkv-policy) LKV_POLICY="$2"; shift 2 ;;
    --lcv-policy) LCV_POLICY="$2"; shift 2 ;;
    --seed) SEED="$2"; shift 2 ;;
    --condition) CONDITION="$2"; shift 2 ;;
    --out) OUT="$2"; shift 2 ;;
    --duration) DURATION="$2"; shift 2 ;;
    --dt) DT="$2"; shift 2 ;;
    --decision-dt) DECISION_DT="$2"; shift 2 ;;
    --vehicle-model) MODEL="$2"; shift 2 ;;
    --human-vehicle-model) HUMAN_MODEL="$2"; shift 2 ;;
    --realtime) MODE=realtime; if [[ "${2:-}" =~ ^[+-]?([0-9]+\.?[0-9]*|\.[0-9]+)([eE][-+]?[0-9]+)?$|^[+-]?(nan|inf)$ ]]; then SPEED="$2"; shift; fi; shift ;;
    --network) export ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET; NETWORK=1; shift ;;
    --only) ONLY="$2"; shift 2 ;;
    --start-delay) START_DELAY="$2"; shift 2 ;;
    --no-record) RECORD=0; shift ;;
    --compose) COMPOSE=1; shift ;;
    --input) INPUT="$2"; shift 2 ;;
    --no-joy-publisher) JOY_PUBLISHER=0; shift ;;
    --no-rrd) RRD=0; shift ;;
    --rerun) RERUN="$2"; shift 2 ;;
    --scene) SCENE="$2"; shift 2 ;;
    --background) BACKGROUND="$2"; shift 2 ;;
    --no-safe-distance) SAFE_DISTANCE=false; shift ;;
    -h|--help) usage; exit 0 ;;
    *) echo "run_scenario.sh: unknown option $1 (see --help)" >&2; exit 64 ;;
  esac
done
case "$LKV" in sdp|idm|human|sumo:lc2013*|sumo:sl2015*|highway:idm*) ;;
  *) echo "run_scenario.sh: --lkv must be sdp, idm, human or a peer (sumo:lc2013, sumo:sl2015, highway:idm), got '$LKV'" >&2; exit 64 ;; esac
case "$LCV" in sdp|gt|human|sumo:lc2013*|sumo:sl2015*|highway:mobil*) ;;
  *) echo "run_scenario.sh: --lcv must be sdp, gt, human or a peer (sumo:lc2013, sumo:sl2015, highway:mobil), got '$LCV'" >&2; exit 64 ;; esac
for peer in "$LKV" "$LCV"; do  # a peer's parameters reach the node as one ROS parameter string
  [[ "$peer" != *[\'\"\ ]* ]] || { echo "run_scenario.sh: a driver name must not contain quotes or spaces, got '$peer'" >&2; exit 64; }
done
case "$BACKGROUND" in log|idm) ;; *) echo "run_scenario.sh: --background must be log or idm, got '$BACKGROUND'" >&2; exit 64 ;; esac
if [ -z "$SCENE" ] && { [ "$BACKGROUND" != log ] || [ "$SAFE_DISTANCE" != true ]; }; then
  echo "run_scenario.sh: --background and --no-safe-distance are options of --scene" >&2; exit 64
fi
if [ -n "$SCENE" ] && [ "$MODEL" != point_mass ]; then  # the batch scene runs are point masses (eq. 5)
  echo "run_scenario.sh: --scene runs the models as point masses (as evaluate --scenes); --vehicle-model is for Table I" >&2; exit 64
fi
[[ "$SCENE" != *"'"* ]] || { echo "run_scenario.sh: --scene must not contain a quote" >&2; exit 64; }
case "$HUMAN_MODEL" in point_mass|ks|st) ;; *) echo "run_scenario.sh: --human-vehicle-model must be point_mass, ks or st, got '$HUMAN_MODEL'" >&2; exit 64 ;; esac
[[ "$SEED" =~ ^[0-9]+$ ]] && [ ${#SEED} -le 10 ] && [ "$SEED" -le 4294967295 ] ||
  { echo "run_scenario.sh: --seed must be an integer in [0, 4294967295], got '$SEED'" >&2; exit 64; }
number_in() {  # OPTION VALUE LO HI: a finite decimal number in [LO, HI] (what the nodes' parameters accept)
  if ! [[ "$2" =~ ^[+]?([0-9]+\.?[0-9]*|\.[0-9]+)([eE][-+]?[0-9]+)?$ ]] ||
     ! awk -v v="$2" -v lo="$3" -v hi="$4" 'BEGIN { exit !(v + 0 >= lo + 0 && v + 0 <= hi + 0) }'; then
    echo "run_scenario.sh: $1 must be a number in [$3, $4], got '$2'" >&2; exit 64
  fi
}
number_in --duration "$DURATION" 0.1 3600
number_in --dt "$DT" 0.01 0.05
number_in --decision-dt "$DECISION_DT" 0.01 1
[ -n "$START_DELAY" ] || START_DELAY=$([ "${NETWORK:-0}" = 1 ] && echo 2.0 || echo 1.0)  # discovery over a link is slower
number_in --start-delay "$START_DELAY" 0 60
[ "$MODE" = realtime ] && number_in "--realtime SPEED" "$SPEED" 0.05 20
if [ -n "${ROS_DOMAIN_ID:-}" ] && ! { [[ "$ROS_DOMAIN_ID" =~ ^[0-9]{1,3}$ ]] && [ "$ROS_DOMAIN_ID" -le 232 ]; }; then
  echo "run_scenario.sh: ROS_DOMAIN_ID must be an integer in [0, 232] (the ROS 2 range), got '$ROS_DOMAIN_ID'" >&2; exit 64
fi
[ -n "${ONLY//,/}" ] || { echo "run_scenario.sh: --only takes core, lkv, lcv (comma-separated) or all, got '$ONLY'" >&2; exit 64; }
seen_parts=","
for part in ${ONLY//,/ }; do
  case "$part" in all|core|lkv|lcv) ;; *) echo "run_scenario.sh: --only takes core, lkv, lcv (comma-separated) or all, got '$part'" >&2; exit 64 ;; esac
  [[ "$seen_parts" == *",$part,"* ]] && { echo "run_scenario.sh: --only names $part twice ('$ONLY'): give each part once" >&2; exit 64; }
  seen_parts="$seen_parts$part,"
done
if [ -n "$LKV_POLICY" ] && [ "$LKV" != sdp ]; then
  echo "run_scenario.sh: --lkv-policy is for an SDP LKV, but --lkv is $LKV" >&2; exit 64
fi
if [ -n "$LCV_POLICY" ] && [ "$LCV" != sdp ]; then
  echo "run_scenario.sh: --lcv-policy is for an SDP LCV, but --lcv is $LCV" >&2; exit 64
fi
case "$INPUT" in keyboard|joystick) ;; *) echo "run_scenario.sh: --input must be keyboard or joystick" >&2; exit 64 ;; esac
HUMAN=""
[ "$LKV" = human ] && HUMAN=lkv
[ "$LCV" = human ] && HUMAN="${HUMAN:+$HUMAN,}lcv"
if [ -n "$HUMAN" ]; then
  MODE=realtime  # a person drives: the clock follows the wall clock (--realtime SPEED changes the pace)
fi
[ -n "$OUT" ] || OUT="bags/$LKV-$LCV-$SEED-$(date +%Y%m%d-%H%M%S)"
case "$RERUN" in ""|spawn|serve|connect|save) ;; *) echo "run_scenario.sh: --rerun must be spawn, serve, connect or save" >&2; exit 64 ;; esac
if [ -e "$OUT/metadata.yaml" ] || [ -e "$OUT/summary.json" ] || ls "$OUT"/*.mcap >/dev/null 2>&1; then
  echo "run_scenario.sh: $OUT already holds a run (a bag or summary.json); remove it or give another --out" >&2; exit 64
fi
if [ -e "$OUT" ] && [ ! -d "$OUT" ]; then
  echo "run_scenario.sh: --out $OUT is a file, not a folder" >&2; exit 64
fi
mkdir -p "$OUT/logs" 2>/dev/null || { echo "run_scenario.sh: --out $OUT: cannot create this folder (is a part of it a file?)" >&2; exit 64; }
export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"
if [ -z "${ROS_DOMAIN_ID:-}" ]; then  # a domain of its own, so that concurrent runs cannot cross-talk
  export ROS_DOMAIN_ID=$(( 100 + $$ % 100 ))
  echo "run_scenario.sh: ROS_DOMAIN_ID was not set; this run uses ROS_DOMAIN_ID=$ROS_DOMAIN_ID" >&2
fi
export ROS_LOG_DIR="${ROS_LOG_DIR:-$OUT/logs/ros}"
export RCUTILS_COLORIZED_OUTPUT=0

HERE="$(cd "$(dirname "$0")" && pwd)"
REPO="$(cd "$HERE/../.." && pwd)"
PARAMS="${PARAMS_FILE:-$HERE/../src/lane_change_sim/config/lane_change_sim.yaml}"
# Fast DDS timings (unless a profile is set already): participants announce themselves every 0.5 s, not 3 s (a
# node joining after another waited up to 3 s to hear of it); with --network a lost reliable sample is also
# resent after a heartbeat every 50 ms, not 3 s
PROFILE=fastdds_local.xml; [ "${NETWORK:-0}" = 1 ] && PROFILE=fastdds_network.xml
export FASTRTPS_DEFAULT_PROFILES_FILE="${FASTRTPS_DEFAULT_PROFILES_FILE:-$HERE/../src/lane_change_sim/config/$PROFILE}"
exe() {  # the command that runs executable $1
  if command -v ros2 >/dev/null 2>&1 && ros2 pkg prefix lane_change_sim >/dev/null 2>&1; then
    # what `ros2 run lane_change_sim $1` runs, started directly: signals and exit statuses are then the node's own
    echo "$(ros2 pkg prefix lane_change_sim)/lib/lane_change_sim/$1"
  elif command -v "$1" >/dev/null 2>&1; then
    command -v "$1"
  elif [ -x "$REPO/.venv/bin/$1" ]; then
    echo "$REPO/.venv/bin/$1"
  else
    echo "run_scenario.sh: executable $1 not found (pip install the project, or colcon build and source ros2_ws)" >&2
    exit 2
  fi
}

NAMES=(); PIDS=(); OBSERVER_FAULTS=(); SCRIPT_FAULT=""
export LCS_LAUNCHER_PID=$$  # every node started here ends when this script does, even on SIGKILL (PR_SET_PDEATHSIG)
start() {  # start NAME EXE ARGS...  (EXE may be followed by the executable's own arguments: "simulator idm")
  local name="$1" cmd
  read -ra cmd <<<"$2"
  cmd[0]="$(exe "${cmd[0]}")" || exit 2
  shift 2
  if [ "${STDIO:-}" = tty ]; then
    "${cmd[@]}" --ros-args --log-level "${LOG_LEVEL:-warn}" --params-file "$PARAMS" -p use_sim_time:=true "$@" </dev/tty >/dev/tty 2>"$OUT/logs/$name.log" &
  else
    "${cmd[@]}" --ros-args --log-level "${LOG_LEVEL:-warn}" --params-file "$PARAMS" -p use_sim_time:=true "$@" >"$OUT/logs/$name.log" 2>&1 &
  fi
  NAMES+=("$name"); PIDS+=("$!")
}
stop_all() {  # SIGCONT first: a stopped process handles SIGTERM only once it runs again
  PIDS=($(for p in "${PIDS[@]}"; do [ "$p" != 0 ] && echo "$p"; done))  # 0: gone already (kill 0 is the whole group)
  for pid in "${PIDS[@]}"; do kill -CONT "$pid" 2>/dev/null; kill -TERM "$pid" 2>/dev/null; done
  for _ in $(seq 1 30); do
    alive=0; for pid in "${PIDS[@]}"; do kill -0 "$pid" 2>/dev/null && alive=1; done
    [ $alive = 0 ] && break; sleep 0.1
  done
  for pid in "${PIDS[@]}"; do kill -KILL "$pid" 2>/dev/null; done
  [ ${#PIDS[@]} = 0 ] || wait "${PIDS[@]}" 2>/dev/null  # these only: the converter waits for its go
}
remove_dds_leftovers() {  # the shared-memory segments of this machine's dead Fast DDS participants (killed nodes)
  python3 "$HERE/../src/lane_change_sim/lane_change_sim/dds_leftovers.py" --quiet || true
}
trap 'stop_all; remove_dds_leftovers; exit 130' INT TERM HUP

ros_name() {  # a process's name here (lkv-vehicle_dynamics, sim_clock) -> its ROS node name (/lkv/vehicle_dynamics)
  case "$1" in lkv-*|lcv-*) echo "/${1/-//}" ;; *) echo "/$1" ;; esac
}
exit_text() {  # exit status -> what it means
  if [ "$1" -gt 128 ]; then echo "exit $1: killed by signal $(( $1 - 128 ))"
  elif [ "$1" = 1 ]; then echo "exit 1: crashed"
  else echo "exit $1"; fi
}
fault_summary() {  # node what-happened: summary.json for a run that ended by a fault the supervisor could not judge
  SCRIPT_FAULT=1
  local noticed; noticed=$(date +%s.%N)  # when this script saw it (Unix time): the fault's own bounds count from it
  echo "run_scenario.sh: $2" >&2
  python3 - "$OUT/summary.json" "$1" "$2" "$SEED" "$noticed" <<'PY'
import json, os, sys
path, node, fault, seed, noticed = sys.argv[1:]
try:  # the first judge of the run writes it
    with open(path, "x") as f:
        json.dump({"end_reason": "fault", "fault": fault, "node": node, "seed": int(seed),
                   "fault_noticed_unix_s": float(noticed)}, f, indent=2)
except FileExistsError:
    pass
except OSError as e:  # a full or read-only disk: the fault is on the terminal only (no empty file left)
    print(f"run_scenario.sh: could not write {path}: {e.strerror}", file=sys.stderr)
    if os.path.exists(path) and os.path.getsize(path) == 0:
        os.unlink(path)
PY
}
last_error() {  # the last error line of a node's log, for the message
  grep -hiE "error|exception" "$OUT/logs/$1.log" 2>/dev/null | tail -n 1
}

COMMON=(-p "dt:=$DT")
abs_policy() {  # a relative policy file or zoo folder, made absolute (the nodes may run elsewhere)
  case "$1" in
    /*|"") printf '%s' "$1" ;;
    *.npz|*@*) printf '%s/%s' "$PWD" "$1" ;;
    *) printf '%s' "$1" ;;
  esac
}
driver_args() {  # role kind policy
  local a=(-r "__ns:=/$1" "${COMMON[@]}" -p "decision_dt:=$DECISION_DT")
  [ "$2" = sdp ] && [ -n "$3" ] && a+=(-p "policy:=$(abs_policy "$3")")
  printf '%s\n' "${a[@]}"
}
want() { [ "$ONLY" = all ] || [[ ",$ONLY," == *",$1,"* ]]; }
for role in ${HUMAN//,/ }; do  # a person drives a vehicle of this host from the keyboard: needs a terminal
  if want "$role" && [ "$INPUT" = keyboard ] && ! { [ -t 0 ] || { [ -r /dev/tty ] && : </dev/tty; }; } 2>/dev/null; then
    echo "run_scenario.sh: --input keyboard needs a terminal (or use --input joystick)" >&2; exit 64
  fi
done
rm -f "$OUT/logs/.domain_checked" "$OUT/logs/.moving" "$OUT/logs/clock_fault.json" "$OUT/logs/.clock_seen" "$OUT/logs/.bag_closed"  # a reused --out: no stale marks
# every SDP policy of this host ready before any node starts: a default solved on first use (with its progress
# here), not by a driver while the clock waits for it
PREPARE=()
for role in lkv lcv; do
  want "$role" || continue
  kind=$LKV; policy=$LKV_POLICY
  [ $role = lcv ] && { kind=$LCV; policy=$LCV_POLICY; }
  [ "$kind" = sdp ] && PREPARE+=("$role=$(abs_policy "$policy")")
done
if [ ${#PREPARE[@]} -gt 0 ]; then
  tools="$(command -v policy-tools || { [ -x "$REPO/.venv/bin/policy-tools" ] && echo "$REPO/.venv/bin/policy-tools"; })"
  [ -n "$tools" ] || { echo "run_scenario.sh: policy-tools not found (pip install the project)" >&2; exit 2; }
  "$tools" prepare "${PREPARE[@]}" >"$OUT/logs/prepare.log" || {
    echo "run_scenario.sh: the SDP policies are not usable (policy-tools prepare ${PREPARE[*]}: see above)" >&2; exit 2; }
fi
if want core; then  # the clock first: it makes sure no other run uses this ROS domain before anything else joins it
  AWAIT=""
  [ $RECORD = 1 ] && AWAIT=mcap_recorder
  [ -n "$RERUN" ] && AWAIT="${AWAIT:+$AWAIT,}rerun_bridge"
  start sim_clock sim_clock "${COMMON[@]}" -p "mode:=$MODE" -p "speed:=$SPEED" -p "t_max:=$DURATION" \
    -p "traffic:=$([ -n "$SCENE" ] && echo true || echo false)" \
    -p "hold_start_s:=$START_DELAY" -p "stats_file:=$OUT/clock_stats.json" -p "human:='$HUMAN'" \
    -p "await_observers:='$AWAIT'" -p "joined_file:=$OUT/logs/.clock_joined" -p "ready_file:=$OUT/logs/.domain_checked" \
    -p "fault_file:=$OUT/logs/clock_fault.json" \
    -p "moving_file:=$OUT/logs/.moving"
  CLOCK_PID=${PIDS[-1]}
  # the other nodes start once the clock has joined the domain, and do their imports while it checks the domain
  # (on two cores, seven processes importing together held up the clock's own imports, and the check with them);
  # they join the domain only once the clock has checked it
  for _ in $(seq 1 200); do { [ -e "$OUT/logs/.clock_joined" ] || ! kill -0 "$CLOCK_PID" 2>/dev/null; } && break; sleep 0.05; done
  export LCS_START_AFTER="$OUT/logs/.domain_checked"
fi
RUN_TOPICS=/clock,/run/status,/run/initial_conditions,/lkv/odom,/lcv/odom,/lkv/accel,/lcv/accel,/lkv/cmd,/lcv/cmd
[ -n "$SCENE" ] && RUN_TOPICS="$RUN_TOPICS,/traffic/vehicles,/traffic/status"
SCENE_ARGS=()
[ -n "$SCENE" ] && SCENE_ARGS=(-p "scene:='$SCENE'" -p "background:=$BACKGROUND")
if want core && [ $RECORD = 1 ]; then
  start mcap_recorder mcap_recorder -p "out:=$OUT" -p "required_topics:=$RUN_TOPICS" \
    -p "run_args:='${ARGS//\'/}'"
fi
# the bag's converter to run.rrd starts once the nodes are up (a vehicle has the first /clock: the start's imports
# are over), loads Rerun (2-3 s) while the run goes on, and converts once the bag is closed (told by the file
# .bag_closed), instead of loading after the run.  (At the lowest priority from the launch instead, it took
# minutes to convert under the test suite's load.)
RRD_PID=0
start_converter() {  # start_converter [--after FILE]
  "$(exe bag_tools)" to-rrd "$OUT" -o "$OUT/run.rrd" "$@" >"$OUT/logs/to-rrd.log" 2>&1 &
  RRD_PID=$!
}
if want core && [ -n "$RERUN" ]; then
  start rerun_bridge rerun_bridge -p "sink:=$RERUN" -p "out:=$OUT/live.rrd"
fi
if want core; then
  start scenario_supervisor scenario_supervisor "${COMMON[@]}" -p "domain_checked:=true" -p "seed:=$SEED" -p "condition:=$CONDITION" \
    -p "t_max:=$DURATION" -p "decision_dt:=$DECISION_DT" -p "vehicle_model:=$MODEL" -p "out:=$OUT" \
    -p "lkv_model:=$LKV${LKV_POLICY:+:$LKV_POLICY}" -p "lcv_model:=$LCV${LCV_POLICY:+:$LCV_POLICY}" \
    "${SCENE_ARGS[@]}" ${SCENE:+-p "safe_distance:=$SAFE_DISTANCE"}
  [ -n "$SCENE" ] && start traffic_player traffic_player "${COMMON[@]}" "${SCENE_ARGS[@]}"
fi
if [ "$ONLY" != all ]; then  # say what this host waits for, and how long (sim_clock's startup_timeout_s)
  others=""; for g in core lkv lcv; do want "$g" || others="${others:+$others, }$g"; done
  echo "run_scenario.sh: --only $ONLY: $others must run on another host, on ROS_DOMAIN_ID=$ROS_DOMAIN_ID$(want core &&
    echo "; the run ends as a fault if they have not answered within 60 s" || echo "; nodes here give up after 120 s without a clock")" >&2
fi
for role in lkv lcv; do
  want "$role" || continue
  kind=$LKV; policy=$LKV_POLICY
  [ $role = lcv ] && { kind=$LCV; policy=$LCV_POLICY; }
  vmodel=$MODEL
  [ "$kind" = human ] && vmodel=$HUMAN_MODEL
  watchdog=0.0  # the clock does not wait for a person's commands: a late one, the vehicle drives itself safely
  [ "$kind" = human ] && watchdog=0.5
  vargs=(-r "__ns:=/$role" "${COMMON[@]}" -p "vehicle_model:=$vmodel" -p "cmd_timeout_s:=$watchdog"
    -p "first_clock_file:=$OUT/logs/.clock_seen")
  if [ $COMPOSE = 1 ] && [ "$kind" != human ]; then  # one process, both nodes: each reads its own parameters
    mapfile -t dargs < <(driver_args "$role" "$kind" "$policy")
    if [[ "$kind" == *:* ]]; then
      start "$role-simulator" "simulator peer" "${vargs[@]}" "${dargs[@]}" -p "model:=$kind"
    else
      start "$role-simulator" "simulator $kind" "${vargs[@]}" "${dargs[@]}"
    fi
    continue
  fi
  start "$role-vehicle_dynamics" vehicle_dynamics "${vargs[@]}"
  if [ "$kind" = human ]; then
    if [ "$INPUT" = keyboard ]; then  # on this terminal; its log (stderr) goes to the log file
      STDIO=tty start "$role-teleop_keyboard" teleop_keyboard -r "__ns:=/$role" "${COMMON[@]}"
    else
      start "$role-teleop_joystick" teleop_joystick -r "__ns:=/$role" "${COMMON[@]}"
      [ $JOY_PUBLISHER = 1 ] && start joy_publisher joy_publisher
    fi
    continue
  fi
  mapfile -t dargs < <(driver_args "$role" "$kind" "$policy")
  if [[ "$kind" == *:* ]]; then  # a peer: one node for all of them, the model a parameter
    start "$role-peer_driver" peer_driver "${dargs[@]}" -p "model:=$kind"
  else
    start "$role-${kind}_driver" "${kind}_driver" "${dargs[@]}"
  fi
done
if want core; then  # the clock's domain check: a run refused there stops the nodes that wait for it
  for _ in $(seq 1 300); do
    [ -e "$OUT/logs/.domain_checked" ] && break
    if ! kill -0 "$CLOCK_PID" 2>/dev/null; then
      wait "$CLOCK_PID"; rc=$?
      if [ $rc = 2 ]; then
        echo "run_scenario.sh: sim_clock could not start:" >&2
        grep -hiE "error|exception" "$OUT/logs/sim_clock.log" | tail -n 3 >&2
      else
        fault_summary /sim_clock "/sim_clock stopped before the run started ($(exit_text $rc)) $(last_error sim_clock)"
        rc=20
      fi
      stop_all; exit $rc
    fi
    sleep 0.05
  done
fi

# wait for the run to end: the supervisor (or, with --only, every node started here) exits
status=""; waiting_since=$SECONDS; said=0
while [ -z "$status" ]; do
  sleep 0.2
  if want core && [ $RECORD = 1 ] && [ $RRD = 1 ] && [ "$RRD_PID" = 0 ] && [ -e "$OUT/logs/.clock_seen" ]; then
    start_converter --after "$OUT/logs/.bag_closed"
  fi
  if ! want core && [ ! -e "$OUT/logs/.clock_seen" ] && [ $(( SECONDS - waiting_since )) -ge $(( said + 15 )) ]; then
    said=$(( SECONDS - waiting_since ))  # a host without the core: say every 15 s that it still waits, and for what
    echo "run_scenario.sh: still waiting for the core host's clock (sim_clock) on ROS_DOMAIN_ID=$ROS_DOMAIN_ID:" \
      "${said} s so far; the nodes here give up after 120 s" >&2
  fi
  for i in "${!PIDS[@]}"; do
    pid=${PIDS[$i]}; name=${NAMES[$i]}
    kill -0 "$pid" 2>/dev/null && continue
    wait "$pid"; rc=$?
    PIDS[$i]=0
    if [ $rc = 2 ]; then  # a start-up error (bad parameter, policy file): report it and stop the others
      echo "run_scenario.sh: $name could not start:" >&2
      grep -hiE "error|exception" "$OUT/logs/$name.log" | tail -n 3 >&2
      status=2; break
    fi
    if [ "$name" = mcap_recorder ] && [ $rc = 28 ]; then  # DISK_FULL: the record cannot go on, nor can the run
      fault_summary /mcap_recorder "the disk of $OUT is full ($(df -h --output=target,avail "$OUT" 2>/dev/null |
        tail -n 1 | awk '{print $1 ", " $2 " free"}')): /mcap_recorder stopped recording; the bag is readable up to its last flush"
      rec_died=$rc; status=20; break
    fi
    if [ "$name" = mcap_recorder ] || [ "$name" = rerun_bridge ]; then
      if [ $rc != 0 ] && [ ! -e "$OUT/logs/.moving" ]; then  # the run was asked with it: it cannot start as asked
        fault_summary "$(ros_name "$name")" "$(ros_name "$name") stopped before the run started ($(exit_text $rc)) $(last_error "$name")"
        status=20; break
      fi
      if [ $rc != 0 ]; then  # the run goes on without it (20: it saw the clock stop, and closed its output)
        echo "run_scenario.sh: $name stopped early ($(exit_text $rc); see $OUT/logs/$name.log)" >&2
        OBSERVER_FAULTS+=("$(ros_name "$name") stopped before the run ended ($(exit_text $rc))")
        [ "$name" = mcap_recorder ] && rec_died=$rc
      fi
      continue
    fi
    if [ "$name" = scenario_supervisor ]; then
      judged=""  # the exit status its summary stands for, when it is not the one it exited with
      [ -f "$OUT/summary.json" ] && [[ " 0 10 11 12 20 " != *" $rc "* ]] && judged=$(python3 -c "import json, sys
codes = {'completed': 0, 'collision': 10, 'timeout': 11, 'off_road': 12, 'fault': 20}
try:
    print(codes[json.load(open(sys.argv[1]))['end_reason']])
except (OSError, ValueError, KeyError):
    pass" "$OUT/summary.json")
      if [ -f "$OUT/summary.json" ] && [[ " 0 10 11 12 20 " == *" $rc "* ]]; then
        status=$rc
      elif [ -n "$judged" ]; then  # it judged the run (its summary is complete), then did not end cleanly: a DDS
        # teardown that hung holding the GIL ends with 1 (run() in common.py); the judgement stands
        echo "run_scenario.sh: /scenario_supervisor did not end cleanly after it judged the run ($(exit_text $rc));" \
          "the run's result is its summary's" >&2
        status=$judged
      else  # killed, or stopped before it judged the run: a fault of that node, never a success
        fault_summary /scenario_supervisor "/scenario_supervisor stopped before the run ended ($(exit_text $rc)) $(last_error scenario_supervisor)"
        status=20
      fi
      break
    fi
    if [ "$name" = sim_clock ]; then  # 20: a participant stopped answering; else the clock itself stopped
      sup=""; for j in "${!NAMES[@]}"; do [ "${NAMES[$j]}" = scenario_supervisor ] && sup=${PIDS[$j]}; done
      if [[ " 0 10 11 12 20 " == *" $rc "* ]] && ! grep -qF '"node": "/scenario_supervisor"' "$OUT/logs/clock_fault.json" 2>/dev/null; then
        # the run's end (or a fault the clock found in another node): let the supervisor write (not if it is the one
        # that stopped answering: a stopped supervisor writes nothing)
        for _ in $(seq 1 30); do { [ -z "$sup" ] || ! kill -0 "$sup" 2>/dev/null; } && break; sleep 0.1; done
      fi
      if [ $rc = 20 ]; then  # the clock named who stopped answering; the supervisor reports it, unless it is the one
        if [ ! -f "$OUT/summary.json" ]; then
          mapfile -t cf < <(python3 -c "import json, sys
try:
    f = json.load(open(sys.argv[1]))
    print(f['node']); print(f['fault'])
except (OSError, ValueError, KeyError):
    print('/sim_clock'); print('/sim_clock ended the run as a fault without saying why (no clock_fault.json)')" "$OUT/logs/clock_fault.json")
          fault_summary "${cf[0]}" "${cf[1]}"
        fi
        status=20; break
      fi
      if [ -n "$sup" ] && kill -0 "$sup" 2>/dev/null && [ ! -f "$OUT/summary.json" ]; then  # the run is not over
        # (the supervisor writes summary.json before it reports the end the clock stops on): nothing drives it any more
        fault_summary /sim_clock "/sim_clock stopped before the run ended ($(exit_text $rc)) $(last_error sim_clock)"
        status=20; break
      fi
      continue
    fi
    if [ $rc != 0 ] && [ $rc != 20 ]; then  # killed or crashed mid-run (0, 20: it saw the run end or the clock stop)
      if want core; then
        fault_summary "$(ros_name "$name")" "$(ros_name "$name") stopped before the run ended ($(exit_text $rc)) $(last_error "$name")"
        status=20; break
      fi
      echo "run_scenario.sh: $(ros_name "$name") stopped ($(exit_text $rc)) $(last_error "$name"); stopping this host's" \
        "nodes (the core host's clock ends the run)" >&2
      status=20; break
    fi
    if [ $rc = 20 ] && ! want core; then  # no clock at all, or the core's clock stopped: this host's run failed
      echo "run_scenario.sh: $(ros_name "$name") ended: $(grep -h "ending" "$OUT/logs/$name.log" | tail -n 1 |
        sed 's/^.*\]: //')" >&2
      status=20; break
    fi
  done
  if ! want core && [ -z "$status" ]; then  # no judge here: the run is over for this host once its nodes are
    running=0; for i in "${!PIDS[@]}"; do [ "${PIDS[$i]}" != 0 ] && kill -0 "${PIDS[$i]}" 2>/dev/null && running=1; done
    [ $running = 0 ] && status=0
  fi
done
is_observer() { [ "$1" = mcap_recorder ] || [ "$1" = rerun_bridge ]; }
if [ -n "${SCRIPT_FAULT:-}" ]; then  # this script judged the run: stop the participants before any other judge can
  for i in "${!PIDS[@]}"; do
    [ "${PIDS[$i]}" = 0 ] || is_observer "${NAMES[$i]}" || { kill -CONT "${PIDS[$i]}" 2>/dev/null; kill -TERM "${PIDS[$i]}" 2>/dev/null; }
  done
fi
# the observers close their output by themselves at the end of the run: give them 5 s together (none after a
# fault this script judged), then stop them all at once and give them 5 s more together (each closes its output
# on SIGTERM; woken first, should it be stopped); one that had to be stopped missed the end of the run
alive_of() { local i; for i in "$@"; do [ "${PIDS[$i]}" != 0 ] && kill -0 "${PIDS[$i]}" 2>/dev/null && echo "$i"; done; }  # (kill 0: the group)
obs=(); for i in "${!PIDS[@]}"; do is_observer "${NAMES[$i]}" && [ "${PIDS[$i]}" != 0 ] && obs+=("$i"); done
rec_rc=""  # the recorder's exit status (one that ended already: as the loop above saw it)
for i in "${!NAMES[@]}"; do [ "${NAMES[$i]}" = mcap_recorder ] && [ "${PIDS[$i]}" = 0 ] && rec_rc=${rec_died:-0}; done
if [ -z "${SCRIPT_FAULT:-}" ]; then
  for _ in $(seq 1 50); do [ -z "$(alive_of "${obs[@]}")" ] && break; sleep 0.1; done
fi
late=($(alive_of "${obs[@]}"))
for i in "${late[@]}"; do kill -CONT "${PIDS[$i]}" 2>/dev/null; kill -TERM "${PIDS[$i]}" 2>/dev/null; done
for _ in $(seq 1 50); do [ -z "$(alive_of "${late[@]}")" ] && break; sleep 0.1; done
for i in $(alive_of "${late[@]}"); do kill -KILL "${PIDS[$i]}" 2>/dev/null; done
for i in "${obs[@]}"; do
  name=${NAMES[$i]}
  wait "${PIDS[$i]}"; rc=$?; PIDS[$i]=0
  if [[ " ${late[*]} " == *" $i "* ]] && [ "$status" != 20 ] && [ "$status" != 2 ]; then
    OBSERVER_FAULTS+=("$(ros_name "$name") did not see the end of the run (stopped or behind): its output ends before it")
  fi
  [ "$name" = mcap_recorder ] && rec_rc=$rc
  [ "$name" = mcap_recorder ] && [ $rc = 28 ] &&  # the disk filled up as the recorder closed the bag
    OBSERVER_FAULTS+=("/mcap_recorder the disk of $OUT is full: the bag ends before the run (readable up to its last flush)")
done
PIDS=($(for p in "${PIDS[@]}"; do [ "$p" != 0 ] && echo "$p"; done))
stop_all
remove_dds_leftovers & LEFTOVERS_PID=$!  # meanwhile: the bag's completion, the Rerun conversion
if [ -n "$rec_rc" ]; then
  if [ "$rec_rc" != 0 ] && [ "$rec_rc" != 20 ] && [ "$rec_rc" != 28 ] && ls "$OUT"/*.mcap >/dev/null 2>&1; then  # killed or crashed: complete the bag
    echo "run_scenario.sh: the recorder did not close the bag ($rec_rc); reindexing $OUT" >&2
    $(exe bag_tools) reindex "$OUT" >&2
  fi
  if [ $RRD = 1 ] && ls "$OUT"/*.mcap >/dev/null 2>&1; then
    if [ "$RRD_PID" != 0 ]; then touch "$OUT/logs/.bag_closed"; else start_converter; fi
    wait "$RRD_PID" || echo "run_scenario.sh: could not write $OUT/run.rrd (see $OUT/logs/to-rrd.log)" >&2
    RRD_PID=0
  fi
fi
if [ "$RRD_PID" != 0 ]; then kill "$RRD_PID" 2>/dev/null; wait "$RRD_PID" 2>/dev/null; fi  # no bag to convert
if [ ${#OBSERVER_FAULTS[@]} -gt 0 ] && [ -f "$OUT/summary.json" ]; then  # the run's result stands; its record does not
  python3 - "$OUT/summary.json" "${OBSERVER_FAULTS[@]}" <<'PY'
import json, sys
s = json.load(open(sys.argv[1]))
s["observer_faults"] = [{"node": f.split(" ", 1)[0], "fault": f.split(" ", 1)[1]} for f in sys.argv[2:]]
json.dump(s, open(sys.argv[1], "w"), indent=2, sort_keys=True)
PY
  [ "$status" = 20 ] || [ "$status" = 2 ] || status=21
fi
if [ -f "$OUT/summary.json" ]; then
  echo "run_scenario.sh: $(python3 -c "import json,sys; s=json.load(open(sys.argv[1])); print(f\"{s['end_reason']} after {s.get('duration', 0):.2f} s (seed {s['seed']})\")" "$OUT/summary.json"); wrote $OUT/summary.json"
fi
wait "$LEFTOVERS_PID"
exit "$status"
}
main "$@"
