<?xml version="1.0" encoding="UTF-8"?>
<!-- Fast DDS profile for the runs of run_scenario.sh on one host (selected through FASTRTPS_DEFAULT_PROFILES_FILE
     unless that is already set; Fast DDS 2.14 ignores FASTDDS_DEFAULT_PROFILES_FILE).

     A participant announces itself to the others a few times as it starts, then once per announcement period,
     3 s by default.  One that joins after another learns of the earlier one only from that periodic
     announcement: a node that joined a run last waited up to 3 s for its first message (measured: a subscriber
     joining seven idle publishers had the last of them 2.7-3.5 s later in seven of nine tries).  With a 0.5 s
     period the last came within 0.04-1.1 s (four tries).  It costs little: eight idle participants used 0.17-0.19
     CPU-s in 10 s (with the 3 s period 0.06-0.09).  The lease (how long a silent participant stays in the graph)
     keeps its default, 20 s.  The ROS QoS of each topic still comes from the code. -->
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
  </profiles>
</dds>
