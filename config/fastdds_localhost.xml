<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Loopback-only Fast DDS profile for every avic ROS process (tests, benches, runs).

  Fast DDS 2.14 (ROS 2 Jazzy) reads it from FASTRTPS_DEFAULT_PROFILES_FILE (it ignores
  FASTDDS_DEFAULT_PROFILES_FILE); avic_control.ros_env.ros_environment() sets both.

  - The default participant profile replaces the builtin transports (useBuiltinTransports
    false) by a UDPv4 transport whose interface whitelist is 127.0.0.1 only, plus shared
    memory. Nothing is sent to or received from any address outside 127.0.0.0/8.
  - Discovery is unicast on 127.0.0.1 (metatraffic unicast locator + initial peer), so no
    participant opens a multicast socket; ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST says the
    same to rmw_fastrtps. Ports stay the standard RTPS ones for the domain id (port 0 = auto).
  - Fast DDS falls back to its defaults WITHOUT failing when this file does not parse:
    test/test_ros_runtime.py checks the bound sockets, keep that test when editing this file.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>avic_udpv4_loopback</transport_id>
      <type>UDPv4</type>
      <interfaceWhiteList>
        <address>127.0.0.1</address>
      </interfaceWhiteList>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>avic_shm</transport_id>
      <type>SHM</type>
    </transport_descriptor>
  </transport_descriptors>

  <participant profile_name="avic_localhost_participant" is_default_profile="true">
    <rtps>
      <builtin>
        <metatrafficUnicastLocatorList>
          <locator>
            <udpv4>
              <address>127.0.0.1</address>
            </udpv4>
          </locator>
        </metatrafficUnicastLocatorList>
        <initialPeersList>
          <locator>
            <udpv4>
              <address>127.0.0.1</address>
            </udpv4>
          </locator>
        </initialPeersList>
      </builtin>
      <userTransports>
        <transport_id>avic_udpv4_loopback</transport_id>
        <transport_id>avic_shm</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>

  <data_writer profile_name="avic_writer" is_default_profile="true">
    <times>
      <heartbeatPeriod>
        <sec>0</sec>
        <nanosec>50000000</nanosec>
      </heartbeatPeriod>
    </times>
  </data_writer>
</profiles>
