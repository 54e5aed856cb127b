cmake_minimum_required(VERSION 3.16)
project(wms_msgs C CXX)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(builtin_interfaces REQUIRED)
find_package(std_msgs REQUIRED)

# The PyPI wheels of ROS 2 export include paths of the machine that built them
# (/opt/python/...). Drop the ones that do not exist here, or CMake refuses to generate.
foreach(dep builtin_interfaces std_msgs)
  set(target ${dep}::${dep}__rosidl_generator_py)
  if(TARGET ${target})
    get_target_property(dirs ${target} INTERFACE_INCLUDE_DIRECTORIES)
    set(existing "")
    foreach(dir IN LISTS dirs)
      if(EXISTS "${dir}")
        list(APPEND existing "${dir}")
      endif()
    endforeach()
    set_target_properties(${target} PROPERTIES INTERFACE_INCLUDE_DIRECTORIES "${existing}")
  endif()
endforeach()

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/RobotStatus.msg"
  "msg/TaskArrival.msg"
  "msg/TaskCompletion.msg"
  "msg/WarehouseReport.msg"
  "msg/Assignment.msg"
  "msg/AssignmentArray.msg"
  "msg/QueueState.msg"
  "msg/FedRound.msg"
  "msg/TensorSpec.msg"
  "msg/ModelWeights.msg"
  DEPENDENCIES builtin_interfaces std_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
