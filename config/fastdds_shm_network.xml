<?xml version="1.0" encoding="UTF-8"?>
<!--
  Fast DDS profile for large best-effort point clouds, with peers on other machines too.

  As fastdds_shm.xml, processes on the same host exchange data through shared memory (16 MiB
  segments), but the UDPv4 transport is open on every interface instead of the loopback one
  only: RViz on a laptop, or a driver on another computer, discovers the node and gets its
  messages over the network (where large best-effort clouds still lose fragments: publish them
  reliably, or keep the large streams on one host).

  Use it with:  export FASTRTPS_DEFAULT_PROFILES_FILE=<share>/cross_pcr_ros/config/fastdds_shm_network.xml
  (the launch file: dds_profile:=<that path>). Every process on the data path needs a profile
  with the SHM transport for the shared memory to be used between them.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>cross_pcr_shm</transport_id>
      <type>SHM</type>
      <segment_size>16777216</segment_size>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>cross_pcr_udp</transport_id>
      <type>UDPv4</type>
    </transport_descriptor>
  </transport_descriptors>

  <participant profile_name="cross_pcr_shm_network_participant" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>cross_pcr_shm</transport_id>
        <transport_id>cross_pcr_udp</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
