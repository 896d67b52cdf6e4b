<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>bcmhe_ros</name>
  <version>0.1.0</version>
  <description>
    2D visual-inertial-odometry landmark SLAM with the distributed block-coordinate
    moving horizon estimator (BC-MHE) of Flayac and Shames: a simulator node, an
    estimator node, MCAP record/replay tools and a benchmark.
  </description>
  <maintainer email="bcmhe-dev@example.com">bcmhe developers</maintainer>
  <license>Apache-2.0</license>

  <!-- ament_python needs no buildtool_depend: it is a build type, not a package
       (cf. ros2 pkg create and ros2/demos demo_nodes_py). -->

  <!-- ROS client library and message packages. test_packaging.py checks that every
       `from <pkg>.msg import` in bcmhe_ros/ and sim_ros/ is listed here. -->
  <exec_depend>rclpy</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <!-- /tf where available (ros/transforms.py imports it when present; the PyPI wheels of
       this repository's venv lack it and the nodes then log that TF is off). -->
  <exec_depend>tf2_msgs</exec_depend>

  <!-- Third-party Python. Every key below is in ros/rosdistro rosdep/python.yaml (checked
       against its master branch): python3-numpy, python3-scipy, python3-yaml,
       python3-matplotlib (apt), casadi-pip and mcap-ros2-support (pip; the latter pulls in
       mcap, whose own requirements are zstandard and lz4). threadpoolctl has no rosdep key:
       `pip install threadpoolctl` (README, "With a ROS install"). -->
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>casadi-pip</exec_depend>
  <exec_depend>mcap-ros2-support</exec_depend>

  <test_depend>python3-pytest</test_depend>
  <!-- rosbags decodes the bags in the tests, as a third-party reader would. -->
  <test_depend>python3-rosbags-pip</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
