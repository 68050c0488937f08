<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS transports for a localizer and its camera on one machine (mpf_ros).

  The default shared-memory segment (512 KiB) is smaller than one 640x480 rgb8 frame, so every
  image falls back to UDP fragments. This profile gives shared memory a 16 MiB segment (about
  17 such frames, two 1920x1080 rgb8 frames) and keeps UDP, which still carries discovery and
  any reader on another process that cannot map the segment, on the loopback interface only.
  Use it with:
    export FASTRTPS_DEFAULT_PROFILES_FILE=<prefix>/share/mpf_ros/config/fastdds_localhost.xml
  (Fast DDS 2.x reads FASTRTPS_DEFAULT_PROFILES_FILE; 3.x reads FASTDDS_DEFAULT_PROFILES_FILE.)
  For a camera or a navigation stack on another machine, remove the interface whitelist.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>mpf_shm</transport_id>
      <type>SHM</type>
      <segment_size>16777216</segment_size>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>mpf_udp_loopback</transport_id>
      <type>UDPv4</type>
      <interfaceWhiteList>
        <address>127.0.0.1</address>
      </interfaceWhiteList>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="mpf_ros_localhost" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>mpf_shm</transport_id>
        <transport_id>mpf_udp_loopback</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
