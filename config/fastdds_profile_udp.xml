<?xml version="1.0" encoding="UTF-8" ?>
<!-- rigsplat's Fast DDS profile without shared memory (rigsplat launch option transport udp):
     UDPv4 only, so every sample between two nodes goes through the network stack as it
     would between two hosts. This host only: the loopback profile (fastdds_profile.xml) less
     its SHM transport, with the same UDPv4 transport (interfaceWhiteList 127.0.0.1) and the
     same discovery (unicast to 127.0.0.1, no multicast, maxInitialPeersRange 32). Loaded like
     the default profile (FASTRTPS_DEFAULT_PROFILES_FILE / FASTDDS_DEFAULT_PROFILES_FILE, with
     ROS_AUTOMATIC_DISCOVERY_RANGE=SYSTEM_DEFAULT; ros_env.py sets both).

     On two hosts, copy this file and put the host's own address (not 127.0.0.1) in
     interfaceWhiteList and metatrafficUnicastLocatorList, and the other host's address in
     initialPeersList (see the README, "Running the mapper on a second machine"). -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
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
