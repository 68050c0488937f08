"""Start the mpf_ros localizer:

    ros2 launch mpf_ros localizer.launch.py map_path:=/path/to/map.npz \
        image_topic:=/camera/image_raw autostart:=true [params_file:=my.yaml]

``params_file`` defaults to the installed ``config/localizer.yaml`` (every parameter with its
default and description); ``map_path``, ``image_topic`` and ``autostart`` given here override
it. With ``autostart:=false`` the node waits in 'unconfigured' for a lifecycle manager (for
example nav2_lifecycle_manager with ``node_names: [mpf_localizer]``).
"""

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node
from launch_ros.parameter_descriptions import ParameterValue
from launch_ros.substitutions import FindPackageShare

from mpf_ros.ros.params import BY_NAME  # the node's one parameter table


def generate_launch_description() -> LaunchDescription:
    default_params = PathJoinSubstitution([FindPackageShare('mpf_ros'), 'config',
                                           'localizer.yaml'])
    return LaunchDescription([
        DeclareLaunchArgument('map_path', description=BY_NAME['map_path'].description),
        DeclareLaunchArgument('image_topic', default_value=BY_NAME['image_topic'].default,
                              description=BY_NAME['image_topic'].description),
        DeclareLaunchArgument('params_file', default_value=default_params,
                              description='ROS 2 parameter file for the node'),
        DeclareLaunchArgument('autostart', default_value='true',  # the node's own is false
                              description=BY_NAME['autostart'].description),
        Node(
            package='mpf_ros', executable='localizer', name='mpf_localizer', output='screen',
            parameters=[
                LaunchConfiguration('params_file'),
                {'map_path': ParameterValue(LaunchConfiguration('map_path'), value_type=str),
                 'image_topic': ParameterValue(LaunchConfiguration('image_topic'),
                                               value_type=str),
                 'autostart': ParameterValue(LaunchConfiguration('autostart'),
                                             value_type=bool)},
            ],
        ),
    ])
