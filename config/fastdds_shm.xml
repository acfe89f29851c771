<?xml version="1.0" encoding="UTF-8"?>
<!--
  Fast DDS profile for large best-effort point clouds on one machine.

  With the default transports, best-effort clouds larger than about 0.5 MB are mostly lost
  (UDP fragments dropped without retransmission). This profile moves data between processes on
  the same host through shared memory (segments of 16 MiB: more than the largest message, e.g.
  a 640 x 480 organised cloud at 32 bytes per point is 9.8 MB) and keeps a UDPv4 transport
  bound to the loopback interface for discovery and as a fallback.

  Use it with:  export FASTRTPS_DEFAULT_PROFILES_FILE=<share>/cross_pcr_ros/config/fastdds_shm.xml
  (the launch file sets it). Every process on the data path needs it. /dev/shm must hold about
  (number of participants) x segment_size.

  Only processes on this host see a process that uses it (UDP on the loopback interface alone).
  For RViz on another computer, or a driver there, use fastdds_shm_network.xml instead.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>cross_pcr_shm</transport_id>
      <type>SHM</type>
      <segment_size>16777216</segment_size>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>cross_pcr_udp_loopback</transport_id>
      <type>UDPv4</type>
      <interfaceWhiteList>
        <address>127.0.0.1</address>
      </interfaceWhiteList>
    </transport_descriptor>
  </transport_descriptors>

  <participant profile_name="cross_pcr_shm_participant" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>cross_pcr_shm</transport_id>
        <transport_id>cross_pcr_udp_loopback</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
