<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS transports for multi-MB point clouds between processes on one machine (occmae_ros.dds_profile).

  Fast DDS's default shared-memory segment is 512 KB, so every larger message (a 64-beam cloud is 2.7-6.6 MB,
  the node's ~/occupancy 0.5-2 MB) is cut into fragments and put together again on the other side. This profile
  gives the shared-memory transport a segment that holds whole messages, and keeps UDPv4 so that processes on
  other machines (and discovery) work as before. It takes effect for the messages a process sends: give it to the
  driver too (FASTRTPS_DEFAULT_PROFILES_FILE) for its clouds to travel whole.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>occmae_shm_large</transport_id>
      <type>SHM</type>
      <!-- bytes; Fast DDS refuses a maxMessageSize above the segment size -->
      <segment_size>16777216</segment_size>
      <maxMessageSize>8388608</maxMessageSize>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>occmae_udp</transport_id>
      <type>UDPv4</type>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="occmae_large_data" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>occmae_shm_large</transport_id>
        <transport_id>occmae_udp</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
