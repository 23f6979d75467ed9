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
    <!-- passcoord_ros: ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST over UDP on 127.0.0.1 alone, without
         Fast DDS's shared-memory transport (which rmw_fastrtps adds for LOCALHOST and no setting takes
         away): shared-memory ports outlive killed processes in /dev/shm, and a port whose reader did
         not wake within a second on a loaded host is replaced under it (passcoord_ros/wire/middleware.py).
         Discovery as rmw's LOCALHOST: no multicast, localhost as the initial peer, 32 participants. -->
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>passcoord_udp_localhost</transport_id>
        <type>UDPv4</type>
        <maxInitialPeersRange>32</maxInitialPeersRange>
        <interfaceWhiteList>
          <address>127.0.0.1</address>
        </interfaceWhiteList>
      </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="passcoord_localhost" is_default_profile="true">
      <rtps>
        <builtin>
          <metatrafficUnicastLocatorList>
            <locator><udpv4><address>127.0.0.1</address></udpv4></locator>
          </metatrafficUnicastLocatorList>
          <initialPeersList>
            <locator><udpv4><address>127.0.0.1</address></udpv4></locator>
          </initialPeersList>
        </builtin>
        <defaultUnicastLocatorList>
          <locator><udpv4><address>127.0.0.1</address></udpv4></locator>
        </defaultUnicastLocatorList>
        <userTransports>
          <transport_id>passcoord_udp_localhost</transport_id>
        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
      </rtps>
    </participant>
  </profiles>
</dds>
