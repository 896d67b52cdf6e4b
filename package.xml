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

  <!-- Third-party Python (rosdep keys from ros/rosdistro rosdep/python.yaml). -->
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <!-- threadpoolctl (the estimator pins BLAS to one thread): Debian/Ubuntu ship it as
       python3-threadpoolctl; if your rosdep has no key for it, pip install -r requirements.txt. -->
  <exec_depend>python3-threadpoolctl</exec_depend>
  <!-- CasADi: rosdep key `casadi-pip` (pip-only; there is no python3-casadi key). -->
  <exec_depend>casadi-pip</exec_depend>
  <!-- MCAP: no key for the `mcap` PyPI package was found in rosdep/python.yaml;
       this follows the pip-key convention (python3-<name>-pip). Until the key exists,
       use `rosdep install -r` or install from requirements.txt. The same holds for
       mcap-ros2-support, zstandard and lz4 (compression back-ends of mcap). -->
  <exec_depend>python3-mcap-pip</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
