<?xml version="1.0" encoding="UTF-8" ?>
<!-- passcoord_ros: every DataReader of an agent holds at most 4 samples, allocated per sample and
     freed when taken, so a flood of huge messages on a neighbour's topic cannot grow the process
     without bound (README, "Faults"). Loaded unless FASTRTPS_DEFAULT_PROFILES_FILE is already set. -->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <data_reader profile_name="passcoord_bounded_reader" is_default_profile="true">
      <historyMemoryPolicy>DYNAMIC</historyMemoryPolicy>
      <topic>
        <resourceLimitsQos>
          <max_samples>4</max_samples>
          <max_instances>1</max_instances>
          <max_samples_per_instance>4</max_samples_per_instance>
          <allocated_samples>2</allocated_samples>
        </resourceLimitsQos>
      </topic>
    </data_reader>
    <!-- every DataWriter: a reliable sample that found a reader full (a flood, or a slow reader) is
         announced again within 100 ms, not at Fast DDS's default heartbeat of 3 s (a lockstep
         neighbour would wait that long for it) -->
    <data_writer profile_name="passcoord_writer" is_default_profile="true">
      <historyMemoryPolicy>DYNAMIC</historyMemoryPolicy>
      <times>
        <heartbeatPeriod>
          <sec>0</sec>
          <nanosec>100000000</nanosec>
        </heartbeatPeriod>
      </times>
    </data_writer>
  </profiles>
</dds>
