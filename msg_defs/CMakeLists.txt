cmake_minimum_required(VERSION 3.21)
project(mpf_ros_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(std_msgs REQUIRED)
find_package(builtin_interfaces REQUIRED)

# ROS 2 from PyPI wheels: the wheels export *__rosidl_generator_py targets whose include
# directories point at the wheel builder's Python. Re-point them at this interpreter. A real
# ROS install does not need this (MPF_ROS_FIX_WHEEL_TARGETS is OFF there by default).
option(MPF_ROS_FIX_WHEEL_TARGETS "Re-point rosidl Python targets of PyPI ROS wheels" OFF)
if(MPF_ROS_FIX_WHEEL_TARGETS)
  find_package(Python3 REQUIRED COMPONENTS Interpreter Development.Module NumPy)
  foreach(dep std_msgs builtin_interfaces)
    if(TARGET ${dep}::${dep}__rosidl_generator_py)
      set_target_properties(${dep}::${dep}__rosidl_generator_py PROPERTIES
        INTERFACE_INCLUDE_DIRECTORIES "${Python3_INCLUDE_DIRS};${Python3_NumPy_INCLUDE_DIRS}")
    endif()
  endforeach()
  get_property(_imported DIRECTORY PROPERTY IMPORTED_TARGETS)
  foreach(t IN LISTS _imported)
    if(t MATCHES "__rosidl_generator_py$")
      set_target_properties(${t} PROPERTIES
        INTERFACE_INCLUDE_DIRECTORIES "${Python3_INCLUDE_DIRS};${Python3_NumPy_INCLUDE_DIRS}")
    endif()
  endforeach()
endif()

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/Match.msg"
  DEPENDENCIES std_msgs builtin_interfaces
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
