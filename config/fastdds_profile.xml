<?xml version="1.0" encoding="UTF-8" ?>
<!-- rigsplat's Fast DDS profile. The default shared-memory segment (0.5 MB) is too small for
     three 640x480 RGB-D streams: about half the frames were lost with it. A 64 MB segment
     carries them; UDPv4 stays for peers on other hosts. Loaded through
     FASTRTPS_DEFAULT_PROFILES_FILE (Fast DDS 2.x) / FASTDDS_DEFAULT_PROFILES_FILE (3.x),
     which the Makefile, the launcher and the tests set. -->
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
