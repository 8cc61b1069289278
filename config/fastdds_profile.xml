<?xml version="1.0" encoding="UTF-8" ?>
<!-- rigsplat's default Fast DDS profile (Fast DDS 2.14, the wheels' version): this host only.
     Loaded through FASTRTPS_DEFAULT_PROFILES_FILE (2.x) / FASTDDS_DEFAULT_PROFILES_FILE (3.x),
     which the Makefile, the launcher and the tests set; a live launch (rigsplat launch, option live) uses
     fastdds_profile_live.xml instead.

     Shared memory: the default segment (0.5 MB) is too small for three 640x480 RGB-D streams
     (about half the frames were lost with it); a 64 MB segment carries them.
     UDPv4: bound to 127.0.0.1 only (interfaceWhiteList, the 2.x tag), and discovery by unicast
     to 127.0.0.1 without multicast (metatrafficUnicastLocatorList + initialPeersList), so no
     socket of a node is bound to 0.0.0.0 or to a network interface. Do not combine it with
     ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST: in that mode rmw_fastrtps adds a 0.0.0.0
     discovery locator, and Fast DDS opens sockets on every interface for it (ros_env.py sets
     SYSTEM_DEFAULT with this profile). maxInitialPeersRange: unicast discovery reaches the
     first 32 participants of a domain on this host (Fast DDS's default, 4, is fewer than a
     launch with its tests' probes). -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>rigsplat_shm</transport_id>
      <type>SHM</type>
      <segment_size>67108864</segment_size>
      <maxInitialPeersRange>32</maxInitialPeersRange>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>rigsplat_udp_loopback</transport_id>
      <type>UDPv4</type>
      <maxInitialPeersRange>32</maxInitialPeersRange>
      <interfaceWhiteList>
        <address>127.0.0.1</address>
      </interfaceWhiteList>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="rigsplat_participant" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>rigsplat_shm</transport_id>
        <transport_id>rigsplat_udp_loopback</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
      <builtin>
        <metatrafficUnicastLocatorList>
          <locator><udpv4><address>127.0.0.1</address></udpv4></locator>
        </metatrafficUnicastLocatorList>
        <initialPeersList>
          <locator><udpv4><address>127.0.0.1</address></udpv4></locator>
        </initialPeersList>
      </builtin>
    </rtps>
  </participant>
</profiles>
