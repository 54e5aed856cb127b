<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>fed_wms</name>
  <version>0.1.0</version>
  <description>Federated PPO scheduling of heterogeneous warehouse robots: the simulated warehouse, the WMS scheduler, the federation server and their tools.</description>
  <maintainer email="maintainers@fed-wms.example.org">fed_wms maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>wms_msgs</exec_depend>

  <!-- python3-pytest is the rosdep key of pytest. -->
  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
