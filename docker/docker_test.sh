#!/usr/bin/env bash
# make docker-test: build the pip image and run it for real, on a private Docker engine of this script's own.
#
#  1. installs what is missing (Debian: docker.io, docker-compose, debootstrap) and starts a private dockerd
#     (overlay2 storage where the kernel mounts overlayfs on the data root, else vfs; no iptables, no default
#     bridge, its own data root, exec root and socket); where no engine can start it prints
#     "docker-test: SKIP: <reason>" and exits 0;
#  2. makes the local base image once (debootstrap of Debian bookworm with Python 3.11 from the machine's
#     apt mirror, docker import; cached in $LCS_DOCKER_CACHE and in the engine's data root);
#  3. builds docker/Dockerfile's pip target on it (--network host; the machine's CA bundle for pip, where
#     it has one, as a BuildKit secret: used by the build, never stored in the image);
#  4. docker run ... run_scenario.sh --seed 7 --out /bags/run7 (no network, LOCALHOST discovery), then checks
#     the bag and summary.json on the host against the in-process core (docker/check_run.py);
#  5. the paper's set-up through compose (docker/compose.yaml with docker/compose.test.yaml: core, lkv_host,
#     lcv_host on an internal network in 198.51.100.0/24, one ROS_DOMAIN_ID): the run completes, each
#     vehicle's nodes ran in its own container, and the bag holds both vehicles' odometry at every step;
#  6. whatever happens, removes every container, network and file it made and stops its dockerd.
#
# No container uses Docker's default bridge or a private address range.  Settings (environment):
#   LCS_DOCKERD (dockerd)  LCS_DOCKER_CLIENT (/usr/bin/docker)  LCS_DOCKER_INSTALL (1: apt-get what is missing)
#   LCS_DOCKER_STATE (/var/lib/lane-change-sim-docker: the engine's data root, kept between runs)
#   LCS_DOCKER_CACHE (/var/cache/lane-change-sim-docker: the base image's tarball)
#   LCS_DOCKER_START_TIMEOUT (60 s)  LCS_SUBNET (198.51.100.192/27)  LCS_KEEP_BAGS (0)
#   LCS_DOCKER_STORAGE (overlay2 where it works, else vfs: vfs copies the whole image for every container)
set -euo pipefail
REPO="$(cd "$(dirname "$0")/.." && pwd)"
cd "$REPO"
T0=$SECONDS
say() { printf 'docker-test: [%4d s] %s\n' "$(( SECONDS - T0 ))" "$*"; }
skip() { echo "docker-test: SKIP: $*"; exit 0; }
fail() { echo "docker-test: FAIL: $*" >&2; FAILED=1; exit 1; }

DOCKERD="${LCS_DOCKERD:-dockerd}"
STATE="${LCS_DOCKER_STATE:-/var/lib/lane-change-sim-docker}"
CACHE="${LCS_DOCKER_CACHE:-/var/cache/lane-change-sim-docker}"
START_TIMEOUT="${LCS_DOCKER_START_TIMEOUT:-60}"
SUBNET="${LCS_SUBNET:-198.51.100.192/27}"
IMAGE=lane-change-sim:pip-test
RUN_ID="lcs-test-$$"
DOMAIN="${ROS_DOMAIN_ID:-$(( 100 + RANDOM % 100 ))}"
PY="$REPO/.venv/bin/python"
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST ROS_DOMAIN_ID="$DOMAIN"

# ---- cleanup: always ---------------------------------------------------------------------------------
DOCKER=""; RUN_DIR=""; DATA=""; DATA_IS_TEMP=0; DPID=""; ATTEMPT=0; BAGS=""; ROOTFS=""; COMPOSE=(); FAILED=0; POLICY_RC=""
stop_engine() {  # our dockerd (and its containerd, should it outlive it), by pid
  [ -n "$DPID" ] || return 0
  local cpid
  kill -TERM "$DPID" 2>/dev/null
  for _ in $(seq 1 60); do kill -0 "$DPID" 2>/dev/null || break; sleep 0.5; done
  kill -KILL "$DPID" 2>/dev/null
  wait "$DPID" 2>/dev/null
  cpid=$(cat "$RUN_DIR/exec$ATTEMPT/containerd/containerd.pid" 2>/dev/null)
  if [ -n "$cpid" ] && kill -0 "$cpid" 2>/dev/null; then kill -TERM "$cpid"; sleep 2; kill -KILL "$cpid" 2>/dev/null; fi
  DPID=""
  return 0
}
unmount_under() {  # every mount left under $1 (dockerd's netns, a debootstrap's /proc), innermost first
  [ -n "$1" ] || return 0
  awk -v p="$1" '$2 == p || index($2, p "/") == 1 {print $2}' /proc/mounts | sort -r |
    while read -r m; do umount -l "$m" 2>/dev/null; done
  return 0
}
teardown() {  # $1: the exit status so far; removes everything this run made, whatever state it is in (idempotent)
  set +eu
  [ -n "$POLICY_RC" ] && rm -f "$POLICY_RC"; POLICY_RC=""
  if [ -n "$DPID" ] && kill -0 "$DPID" 2>/dev/null; then
    if [ ${#COMPOSE[@]} -gt 0 ]; then timeout 120 "${COMPOSE[@]}" down -v --remove-orphans -t 5 >/dev/null 2>&1; fi
    local ids
    ids=$(timeout 30 "$DOCKER" ps -aq 2>/dev/null)  # the engine is ours alone: every container on it is this run's
    # shellcheck disable=SC2086
    [ -n "$ids" ] && timeout 120 "$DOCKER" rm -f $ids >/dev/null 2>&1
    timeout 30 "$DOCKER" network prune -f >/dev/null 2>&1
  fi
  COMPOSE=()
  stop_engine
  unmount_under "$RUN_DIR"; unmount_under "$ROOTFS"; unmount_under "$DATA"
  [ -n "$ROOTFS" ] && rm -rf "$ROOTFS"; ROOTFS=""
  [ -n "$RUN_DIR" ] && rm -rf "$RUN_DIR"; RUN_DIR=""
  [ "$DATA_IS_TEMP" = 1 ] && rm -rf "$DATA"; DATA_IS_TEMP=0
  if [ -n "$BAGS" ] && [ -d "$BAGS" ]; then
    if { [ "$1" != 0 ] || [ "$FAILED" = 1 ]; } && [ -n "${TEST_ARTIFACTS:-}" ]; then
      mkdir -p "$TEST_ARTIFACTS" && rm -rf "$TEST_ARTIFACTS/docker-test" && cp -r "$BAGS" "$TEST_ARTIFACTS/docker-test" &&
        echo "docker-test: the runs' folders are kept in $TEST_ARTIFACTS/docker-test" >&2
    fi
    if [ "${LCS_KEEP_BAGS:-0}" = 1 ]; then echo "docker-test: bags kept in $BAGS" >&2; else rm -rf "$BAGS"; fi
  fi
  BAGS=""
  return 0
}
cleanup() {
  local rc=$?
  trap - EXIT INT TERM HUP
  teardown "$rc"
  exit "$rc"
}
trap cleanup EXIT
trap 'echo "docker-test: interrupted" >&2; exit 130' INT TERM HUP

# ---- 1. tools and a private engine ------------------------------------------------------------------
[ "$(uname -s)" = Linux ] || skip "a Docker engine needs Linux (this is $(uname -s))"
[ "$(id -u)" = 0 ] || skip "starting a private dockerd needs root"
need=()
if ! [ -x /usr/bin/docker ] || ! { command -v "$DOCKERD" >/dev/null 2>&1 || [ "$DOCKERD" != dockerd ]; }; then
  need+=(docker.io)
fi
command -v docker-compose >/dev/null 2>&1 || need+=(docker-compose)
command -v debootstrap >/dev/null 2>&1 || need+=(debootstrap)
if [ ${#need[@]} -gt 0 ] && [ "${LCS_DOCKER_INSTALL:-1}" = 1 ]; then
  command -v apt-get >/dev/null 2>&1 || skip "no apt-get to install ${need[*]}"
  say "installing ${need[*]} (apt)"
  if [ ! -e /usr/sbin/policy-rc.d ]; then  # the package must not start the system's dockerd (default bridge)
    POLICY_RC=/usr/sbin/policy-rc.d; printf '#!/bin/sh\nexit 101\n' >"$POLICY_RC"; chmod +x "$POLICY_RC"
  fi
  timeout 300 apt-get update -qq >/dev/null 2>&1 || true
  DEBIAN_FRONTEND=noninteractive timeout 600 apt-get install -y -qq --no-install-recommends "${need[@]}" >/dev/null 2>&1 ||
    skip "apt-get could not install ${need[*]}"
  [ -n "$POLICY_RC" ] && rm -f "$POLICY_RC"; POLICY_RC=""
  say "installed in $(( SECONDS - T0 )) s"
fi
# the client of the same Debian package as the daemon (its BuildKit knows --secret without a buildx plugin)
DOCKER="${LCS_DOCKER_CLIENT:-$( [ -x /usr/bin/docker ] && echo /usr/bin/docker || command -v docker || echo docker)}"
command -v "$DOCKERD" >/dev/null 2>&1 || skip "the Docker engine cannot start: $DOCKERD not found (apt-get install docker.io)"
command -v "$DOCKER" >/dev/null 2>&1 || skip "the Docker engine cannot be used: no docker client ($DOCKER)"

RUN_DIR="$(mktemp -d /run/lcs-docker.XXXXXX 2>/dev/null || mktemp -d /tmp/lcs-docker.XXXXXX)"
mkdir -p "$STATE" 2>/dev/null || true
if [ -d "$STATE" ] && { exec 9>"$STATE.lock"; } 2>/dev/null && flock -n 9; then
  DATA="$STATE"  # kept between runs: the base image and the build cache
else
  DATA="$(mktemp -d /var/tmp/lcs-docker-data.XXXXXX)"; DATA_IS_TEMP=1
  SUBNET="${LCS_SUBNET:-198.51.100.224/27}"  # the other run's bridge has the first one
  say "$STATE is in use by another run (or not writable): this run uses an engine data root of its own (cold)"
fi
echo '{}' >"$RUN_DIR/daemon.json"  # not the machine's /etc/docker/daemon.json
overlay_works() {  # can this kernel mount overlayfs with its layers on the data root's file system?
  local d ok=1
  d=$(mktemp -d "$DATA/.overlay-probe.XXXXXX" 2>/dev/null) || return 1
  mkdir -p "$d/l" "$d/u" "$d/w" "$d/m"
  if mount -t overlay overlay -o "lowerdir=$d/l,upperdir=$d/u,workdir=$d/w" "$d/m" 2>/dev/null; then
    touch "$d/m/f" 2>/dev/null && [ -e "$d/u/f" ] && ok=0
    umount "$d/m" 2>/dev/null
  fi
  rm -rf "$d"
  return $ok
}
# overlay2 shares the image's layers between containers; vfs (the fallback) copies the whole image (1.9 GB) for
# each one, which made creating compose's three containers outlast the client's 60 s on a busy machine
STORAGE="${LCS_DOCKER_STORAGE:-$(overlay_works && echo overlay2 || echo vfs)}"
export DOCKER_CONFIG="$RUN_DIR/client" DOCKER_BUILDKIT=1
mkdir -p "$DOCKER_CONFIG"
ATTEMPT=0; WHY=""
start_engine() {  # a dockerd on $DATA; 0 once it answers, else 1 with the reason in WHY (and no dockerd left)
  ATTEMPT=$(( ATTEMPT + 1 ))
  local ex="$RUN_DIR/exec$ATTEMPT" log="$RUN_DIR/dockerd$ATTEMPT.log" deadline last drc
  export DOCKER_HOST="unix://$RUN_DIR/docker$ATTEMPT.sock"
  "$DOCKERD" --config-file "$RUN_DIR/daemon.json" --storage-driver "$STORAGE" --iptables=false --ip-forward=false \
    --ip-masq=false --bridge=none --default-address-pool "base=198.51.100.0/24,size=27" \
    --data-root "$DATA" --exec-root "$ex" -H "$DOCKER_HOST" --pidfile "$RUN_DIR/docker$ATTEMPT.pid" \
    >"$log" 2>&1 </dev/null &
  DPID=$!
  deadline=$(( SECONDS + START_TIMEOUT ))
  until timeout 10 "$DOCKER" version >/dev/null 2>&1; do
    last=$(grep -v '^\s*$' "$log" | tail -n 1 | cut -c1-300 || true)
    if ! kill -0 "$DPID" 2>/dev/null; then
      wait "$DPID" 2>/dev/null && drc=0 || drc=$?
      DPID=""; WHY="$DOCKERD exited with status $drc${last:+: $last}"; return 1
    fi
    if [ $SECONDS -ge $deadline ]; then
      stop_engine; WHY="$DOCKERD did not answer within ${START_TIMEOUT} s${last:+: $last}"; return 1
    fi
    sleep 0.5
  done
}
if ! start_engine && [ "$STORAGE" = overlay2 ] && [ -z "${LCS_DOCKER_STORAGE:-}" ]; then
  say "the engine did not start with overlay2 storage ($WHY); once more with vfs"
  STORAGE=vfs
  start_engine || true
fi
if [ -z "$DPID" ]; then
  [ "$DATA_IS_TEMP" = 0 ] || skip "the Docker engine cannot start: $WHY"
  # perhaps the kept data root is broken (a killed run): once more on a fresh one before giving up
  say "the engine did not start on $DATA ($WHY); once more on a fresh data root"
  unmount_under "$DATA"
  DATA="$(mktemp -d /var/tmp/lcs-docker-data.XXXXXX)"; DATA_IS_TEMP=1
  start_engine || skip "the Docker engine cannot start: $WHY"
fi
say "private engine up: $("$DOCKER" version -f '{{.Server.Version}}'), $STORAGE storage, data root $DATA, socket ${DOCKER_HOST#unix://}"

command -v debootstrap >/dev/null 2>&1 || fail "debootstrap is missing (apt-get install debootstrap)"
if "$DOCKER" compose version >/dev/null 2>&1; then COMPOSE_KIND=v2
elif command -v docker-compose >/dev/null 2>&1; then COMPOSE_KIND=v1
else fail "neither 'docker compose' nor docker-compose is installed (apt-get install docker-compose)"; fi
[ -x "$PY" ] || fail "$PY is missing (make venv)"

# ---- 2. the local base image: Debian bookworm with Python 3.11, python/pip on PATH (a venv) --------------
mirror() {  # the Debian mirror of the machine's apt sources that serves bookworm
  local f uri
  for f in /etc/apt/sources.list /etc/apt/sources.list.d/*.list; do
    [ -f "$f" ] || continue
    uri=$(awk '$1 == "deb" { i = 2; if ($2 ~ /^\[/) { while ($i !~ /\]$/) i++; i++ } if ($(i+1) == "bookworm") { print $i; exit } }' "$f")
    [ -n "$uri" ] && { echo "$uri"; return; }
  done
  for f in /etc/apt/sources.list.d/*.sources; do
    [ -f "$f" ] || continue
    uri=$(awk 'BEGIN { RS = ""; FS = "\n" } {
      u = ""; s = 0; deb = 0
      for (i = 1; i <= NF; i++) {
        if ($i ~ /^URIs:/) { split($i, a, " "); u = a[2] }
        if ($i ~ /^Suites:/) { n = split($i, a, " "); for (j = 2; j <= n; j++) if (a[j] == "bookworm") s = 1 }
        if ($i ~ /^Types:/ && $i ~ /(^|[ \t])deb([ \t]|$)/) deb = 1
        if ($i ~ /^Enabled: *no/) s = 0
      }
      if (u != "" && s && deb) { print u; exit } }' "$f")
    [ -n "$uri" ] && { echo "$uri"; return; }
  done
}
BASE_PKGS="python3,python3-venv,ca-certificates"
BASE_KEY=$(echo "v1 bookworm $BASE_PKGS /opt/venv" | sha256sum | cut -c1-12)
BASE="lane-change-sim-base:bookworm-py311-$BASE_KEY"
TARBALL="$CACHE/base-bookworm-py311-$BASE_KEY.tar"
import_base() {
  timeout 300 "$DOCKER" import \
    --change 'ENV PATH=/opt/venv/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
    --change 'ENV LANG=C.UTF-8' --change 'CMD ["python3"]' "$1" "$BASE" >/dev/null
}
tb=$SECONDS
if "$DOCKER" image inspect "$BASE" >/dev/null 2>&1; then
  say "base image $BASE: cached in the engine"
elif [ -s "$TARBALL" ] && import_base "$TARBALL"; then
  say "base image $BASE: imported from $TARBALL in $(( SECONDS - tb )) s"
else
  MIRROR="$(mirror)"; MIRROR="${MIRROR:-http://deb.debian.org/debian}"
  say "base image: debootstrap --variant=minbase bookworm ($BASE_PKGS) from $MIRROR"
  ROOTFS="$(mktemp -d /var/tmp/lcs-rootfs.XXXXXX)"
  timeout 900 debootstrap --variant=minbase --include="$BASE_PKGS" bookworm "$ROOTFS" "$MIRROR" >"$RUN_DIR/debootstrap.log" 2>&1 ||
    fail "debootstrap failed: $(tail -n 3 "$RUN_DIR/debootstrap.log" | tr '\n' ' ')"
  timeout 120 chroot "$ROOTFS" /usr/bin/python3 -m venv /opt/venv || fail "python3 -m venv failed in the base"
  rm -rf "$ROOTFS"/var/cache/apt/archives/*.deb "$ROOTFS"/var/lib/apt/lists/* "$ROOTFS"/tmp/* "$ROOTFS"/root/.cache
  mkdir -p "$CACHE" 2>/dev/null || true
  if [ -d "$CACHE" ] && [ -w "$CACHE" ]; then
    tar -C "$ROOTFS" --numeric-owner -cf "$TARBALL.$$" . && mv "$TARBALL.$$" "$TARBALL"
    import_base "$TARBALL" || fail "docker import failed"
  else
    tar -C "$ROOTFS" --numeric-owner -c . | import_base - || fail "docker import failed"
  fi
  rm -rf "$ROOTFS"; ROOTFS=""
  say "base image $BASE: made in $(( SECONDS - tb )) s"
fi

# ---- 3. the pip image ---------------------------------------------------------------------------------
ca_bundle() {  # the CA bundle this machine's pip trusts, if it has one of its own
  local c
  for c in "${PIP_CERT:-}" "$("$PY" -m pip config get global.cert 2>/dev/null || true)" \
           "$(sed -n 's/^\s*cert\s*=\s*//p' /etc/pip.conf 2>/dev/null | head -n 1)" \
           "${REQUESTS_CA_BUNDLE:-}" "${SSL_CERT_FILE:-}"; do
    [ -n "$c" ] && [ -s "$c" ] && { echo "$c"; return; }
  done
}
build=(build --network host --progress plain -f docker/Dockerfile --target pip --build-arg "PIP_BASE=$BASE" -t "$IMAGE")
CA="$(ca_bundle)"
if [ -n "$CA" ]; then build+=(--secret "id=pip_ca,src=$CA"); say "pip's CA bundle for the build: $CA (a BuildKit secret, not stored in the image)"; fi
for v in HTTP_PROXY HTTPS_PROXY NO_PROXY http_proxy https_proxy no_proxy; do [ -n "${!v:-}" ] && build+=(--build-arg "$v"); done
tb=$SECONDS
say "building the pip image (log: the tail is printed on failure)"
timeout 1800 "$DOCKER" "${build[@]}" . >"$RUN_DIR/build.log" 2>&1 ||
  { tail -n 40 "$RUN_DIR/build.log" >&2; fail "docker build of the pip target failed"; }
BUILD_S=$(( SECONDS - tb ))
cached=$(grep -c '^#[0-9]* CACHED' "$RUN_DIR/build.log" || true)
SIZE=$("$DOCKER" image inspect -f '{{.Size}}' "$IMAGE")
say "image $IMAGE: $(awk -v s="$SIZE" 'BEGIN { printf "%.2f GB", s / 1e9 }') ($SIZE bytes), built in $BUILD_S s ($cached steps cached)"
if [ -n "$CA" ]; then  # the CA bundle was used, not stored: no file of the image has its bytes
  # (read in a container of the image, whatever the storage driver: the merged file system as a run sees it)
  ca_sum=$(sha256sum <"$CA" | cut -d' ' -f1)
  found=$(timeout 300 "$DOCKER" run --rm --network none --entrypoint /bin/sh "$IMAGE" -c \
    "[ -d /opt/lane_change_sim ] || echo MISSING; [ ! -e /run/secrets/pip_ca ] || echo /run/secrets/pip_ca;
     find / -xdev -type f -size $(stat -c %s "$CA")c -exec sha256sum {} + | grep '^$ca_sum' || true") ||
    fail "could not read the image's files in a container"
  [ "$found" != MISSING ] || fail "the image holds no /opt/lane_change_sim"
  [ -z "$found" ] || fail "the image holds the build's CA bundle: $found"
  say "the image holds no copy of $CA"
fi
# keep what this build used, nothing older (with vfs every layer is a full copy: the image alone takes about
# 3.5 times its size on disk)
tp=$SECONDS
timeout 120 "$DOCKER" image prune -f >/dev/null 2>&1 || true
timeout 300 "$DOCKER" builder prune -f --filter "until=$(( SECONDS - tb + 120 ))s" >/dev/null 2>&1 || true
say "removed older images and build cache ($(( SECONDS - tp )) s)"

# ---- 4. one run in a container, checked on the host against the in-process core -------------------------
mkdir -p "$REPO/bags"
BAGS="$(mktemp -d "$REPO/bags/docker-test.XXXXXX")"
chmod 755 "$BAGS"
say "docker run ... run_scenario.sh --seed 7 --out /bags/run7 (--network none, ROS_DOMAIN_ID=$DOMAIN, LOCALHOST discovery)"
tb=$SECONDS
set +e
timeout 300 "$DOCKER" run --rm --name "$RUN_ID-run7" --label "lcs-test=$RUN_ID" --network none --shm-size 256m \
  -e ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST -e "ROS_DOMAIN_ID=$DOMAIN" -v "$BAGS:/bags" \
  "$IMAGE" ros2_ws/launch/run_scenario.sh --seed 7 --out /bags/run7 >"$BAGS/run7.log" 2>&1
rc=$?
set -e
sed 's/^/  | /' "$BAGS/run7.log"
[ "$rc" != 124 ] || fail "docker run did not end within 300 s"
[ -f "$BAGS/run7/summary.json" ] || fail "docker run exited $rc without writing bags/.../run7/summary.json"
out=$("$PY" docker/check_run.py "$BAGS/run7" --seed 7 --rc "$rc") || fail "the container's run (exit $rc) is not the core's"
say "docker run: $out ($(( SECONDS - tb )) s)"

# ---- 5. the paper's set-up through compose ------------------------------------------------------------
mkdir -p "$BAGS/compose"
export LCS_IMAGE="$IMAGE" LCS_BAGS="$BAGS/compose" LCS_DOMAIN=$(( (DOMAIN + 1 - 100) % 100 + 100 )) LCS_SUBNET="$SUBNET"
if [ "$COMPOSE_KIND" = v2 ]; then
  COMPOSE=("$DOCKER" compose -p "$RUN_ID" -f docker/compose.yaml -f docker/compose.test.yaml --profile sdp)
else  # Debian's docker-compose 1.29 knows no top-level `name:` (the project name is given with -p here)
  sed '/^name:/d' docker/compose.yaml >"$RUN_DIR/compose.yaml"
  COMPOSE=(docker-compose --project-directory docker -p "$RUN_ID" -f "$RUN_DIR/compose.yaml" -f docker/compose.test.yaml --profile sdp)
fi
say "compose: core, lkv_host, lcv_host on an internal network $SUBNET, ROS_DOMAIN_ID=$LCS_DOMAIN ($COMPOSE_KIND)"
tb=$SECONDS
# the client's read timeout is 60 s by default, which creating containers on a busy machine (or on vfs) outlasts:
# give it 5 min, and start once more from nothing should the first attempt fail all the same
export COMPOSE_HTTP_TIMEOUT=300 DOCKER_CLIENT_TIMEOUT=300
if ! timeout 420 "${COMPOSE[@]}" up -d --no-build >"$BAGS/compose-up.log" 2>&1; then
  say "compose up failed once ($(grep -v '^\s*$' "$BAGS/compose-up.log" | tail -n 1 | cut -c1-200)); removing what it made, once more"
  timeout 120 "${COMPOSE[@]}" down -v --remove-orphans -t 5 >/dev/null 2>&1 || true
  rm -rf "${BAGS:?}/compose" && mkdir -p "$BAGS/compose"
  timeout 420 "${COMPOSE[@]}" up -d --no-build >"$BAGS/compose-up.log" 2>&1 || { cat "$BAGS/compose-up.log" >&2; fail "compose up failed twice"; }
fi
declare -A CID
for s in core lkv_host lcv_host; do
  CID[$s]=$("${COMPOSE[@]}" ps -q "$s")
  [ -n "${CID[$s]}" ] || fail "compose started no container for $s"
done
# every container on the test network only, each with an address of its own in $SUBNET
addrs=""
for s in core lkv_host lcv_host; do
  # shellcheck disable=SC2016
  nets=$("$DOCKER" inspect -f '{{range $n, $v := .NetworkSettings.Networks}}{{$n}}={{$v.IPAddress}} {{end}}' "${CID[$s]}")
  addrs="$addrs $s:${nets#*=}"
  "$PY" - "$SUBNET" "$nets" <<'EOF' || fail "$s is not on the test network alone: $nets"
import ipaddress, sys
subnet = ipaddress.ip_network(sys.argv[1])
nets = sys.argv[2].split()
sys.exit(not (len(nets) == 1 and nets[0].split("=")[0].endswith("_sim")
              and ipaddress.ip_address(nets[0].split("=")[1]) in subnet))
EOF
done
[ "$(echo "$addrs" | tr ' ' '\n' | cut -d: -f2 | sort -u | grep -c .)" = 3 ] || fail "the containers share an address:$addrs"
set +e
codes=$(timeout 300 "$DOCKER" wait "${CID[core]}" "${CID[lkv_host]}" "${CID[lcv_host]}")
wrc=$?
set -e
"${COMPOSE[@]}" logs --no-color >"$BAGS/compose.log" 2>&1 || true
[ "$wrc" = 0 ] || { tail -n 30 "$BAGS/compose.log" >&2; fail "the compose run did not end within 300 s"; }
read -r rc_core rc_lkv rc_lcv <<<"$(echo "$codes" | tr '\n' ' ')"
sed 's/^/  | /' "$BAGS/compose.log" | grep -v '^  | Attaching' || true
if [ "$rc_lkv" != 0 ] || [ "$rc_lcv" != 0 ]; then
  tail -n 30 "$BAGS/compose.log" >&2; fail "lkv_host exited $rc_lkv, lcv_host $rc_lcv"
fi
# which nodes ran where: each vehicle's in its own container, none in the core's
for s in lkv_host lcv_host; do
  mkdir -p "$BAGS/compose/$s"
  "$DOCKER" cp "${CID[$s]}:/tmp/host-logs/logs" "$BAGS/compose/$s/" || fail "no logs in $s"
done
for role in lkv lcv; do
  other=$([ $role = lkv ] && echo lcv || echo lkv)
  for node in vehicle_dynamics sdp_driver; do
    [ -f "$BAGS/compose/${role}_host/logs/$role-$node.log" ] || fail "${role}_host did not run the $role's $node"
  done
  [ -z "$(find "$BAGS/compose/${role}_host/logs" -maxdepth 1 -name "$other-*")" ] || fail "${role}_host ran $other nodes"
done
mapfile -t runs < <(find "$BAGS/compose" -maxdepth 2 -name metadata.yaml -printf '%h\n')
[ ${#runs[@]} = 1 ] || fail "expected one bag from the core container, found ${#runs[@]}"
[ -z "$(find "${runs[0]}/logs" -maxdepth 1 -name '*vehicle_dynamics*' -o -maxdepth 1 -name '*_driver*')" ] ||
  fail "the core container ran vehicle nodes"
out=$("$PY" docker/check_run.py "${runs[0]}" --seed 7 --rc "$rc_core") || fail "the compose run (core exit $rc_core) is not the core's"
say "compose: $out; /lkv/odom from lkv_host, /lcv/odom from lcv_host ($(( SECONDS - tb )) s)"
tb=$SECONDS
timeout 120 "${COMPOSE[@]}" down -v --remove-orphans -t 5 >/dev/null 2>&1 || fail "compose down failed"
COMPOSE=()
teardown 0
set -eu
say "stopped every container and the engine, removed what this run made ($(( SECONDS - tb )) s)"
say "PASS in $(( SECONDS - T0 )) s (image build $BUILD_S s)"
echo "docker-test: 3 passed, 0 failed"
