<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>avic</name>
  <version>0.1.0</version>
  <description>Adaptive variable impedance control (AVIC) for multi-axis force tracking on a redundant planar arm,
    with DLS inverse kinematics and null-space singularity avoidance, a plant simulator and a Maxon/myRIO hardware bridge.</description>
  <maintainer email="avic@example.com">avic developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>lifecycle_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <exec_depend>python3-numba</exec_depend>
  <exec_depend>python3-can</exec_depend>
  <exec_depend>python3-msgpack</exec_depend>
  <!-- No apt rosdep keys: canopen, mcap, mcap-ros2-support, dask[distributed], pyarrow, bokeh,
       foxglove-sdk come from pip, before colcon build (README "Install as a package, or with colcon": the pip step, versions of requirements.txt). -->

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
