<?xml version="1.0" encoding="UTF-8" ?>
<!-- rigsplat's Fast DDS profile for a live rig (rigsplat launch, option live): the SLAM nodes
     must see camera drivers on other hosts, so UDPv4 is on every interface with the default
     discovery (multicast 239.255.0.1 and unicast, ports from 7400 + 250 x domain). Anyone
     who can reach these ports and joins the domain can publish on every topic and call every
     service of the nodes; the launcher says so in its log, and the README says how to close
     it (SROS2, which the wheels' Fast DDS cannot do). The shared-memory segment is the
     default profile's 64 MB (see fastdds_profile.xml). -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>rigsplat_shm</transport_id>
      <type>SHM</type>
      <segment_size>67108864</segment_size>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>rigsplat_udp</transport_id>
      <type>UDPv4</type>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="rigsplat_participant" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>rigsplat_shm</transport_id>
        <transport_id>rigsplat_udp</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
