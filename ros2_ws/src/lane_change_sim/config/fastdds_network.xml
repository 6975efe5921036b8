<?xml version="1.0" encoding="UTF-8"?>
<!-- Fast DDS profile for runs across a network (run_scenario.sh --network selects it through
     FASTRTPS_DEFAULT_PROFILES_FILE unless that is already set; Fast DDS 2.14 ignores FASTDDS_DEFAULT_PROFILES_FILE).

     Every lockstep topic is reliable and delivered in order: a lost sample holds back every later one
     (the clock's repeated step and the participants' repeated answers included) until it is resent, and a
     reliable writer resends only after a reader's NACK, which a reader sends only in answer to a heartbeat.
     Fast DDS's default heartbeat period is 3 s: over a link that loses packets every lost sample then costs
     up to 3 s, more when the heartbeat, the NACK or the resent sample is lost too, and the clock's 3 s
     answer timeout ends the run as a fault.  A 50 ms period (about one round trip of a slow link) repairs a
     loss within a few tens of milliseconds.  Heartbeats go out only while a sample is not yet acknowledged,
     so an idle or clean link carries almost none of them.  The ROS QoS of each topic (reliability, history,
     depth, durability) still comes from the code; only these timings come from here.  The participants announce
     themselves every 0.5 s, as in fastdds_local.xml (see there). -->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <participant profile_name="lane_change_sim_participant" is_default_profile="true">
      <rtps>
        <builtin>
          <discovery_config>
            <leaseAnnouncement>
              <sec>0</sec>
              <nanosec>500000000</nanosec>
            </leaseAnnouncement>
          </discovery_config>
        </builtin>
      </rtps>
    </participant>
    <data_writer profile_name="lane_change_sim_network_writer" is_default_profile="true">
      <times>
        <heartbeatPeriod>
          <sec>0</sec>
          <nanosec>50000000</nanosec>
        </heartbeatPeriod>
      </times>
    </data_writer>
  </profiles>
</dds>
