<?xml version="1.0" encoding="UTF-8" ?>
<!-- passcoord_ros: the localhost participant alone, for the nodes whose readers are not bounded
     (the recorder, the Foxglove bridge); fastdds_profile_localhost.xml is it with fastdds_profile.xml. -->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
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
