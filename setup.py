"""ament_python packaging for eha_joint.

Works both ways:

* ``colcon build`` (ament_python) installs the console scripts to ``lib/eha_joint/<exe>`` (see
  ``setup.cfg``) and the data files to ``share/`` so ``ros2 run eha_joint <exe>`` finds them
  (and ``ros2 launch eha_joint eha.launch.xml`` its launch files);
* ``pip install -e .`` puts the console scripts in the venv's ``bin/``; it installs no
  ``data_files``, and ``eha_control.params.config_path`` finds ``config/`` in the source tree.
"""

from glob import glob

from setuptools import find_packages, setup

package_name = 'eha_joint'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(include=['eha_control', 'eha_control.*', 'eha_sim', 'eha_sim.*',
                                     'eha_msgs_py', 'eha_msgs_py.*']),
    data_files=[
        ('share/ament_index/resource_index/packages', [f'resource/{package_name}']),
        (f'share/{package_name}', ['package.xml']),
        (f'share/{package_name}/config', sorted(glob('config/*.yaml'))),
        (f'share/{package_name}/launch', sorted(glob('launch/*.launch.xml'))),
    ],
    python_requires='>=3.11',
    # rclpy and the message packages come from ROS (apt, or the ros-jazzy-* wheels), not from here.
    install_requires=['numpy', 'PyYAML'],
    extras_require={
        'plot': ['matplotlib'],
        'bag': ['mcap', 'rosbags'],
        'test': ['pytest'],
    },
    zip_safe=True,
    maintainer='eha_joint maintainers',
    maintainer_email='eha_joint@example.com',
    description='EHA joint: flatness-based cascade control with a load-torque observer, ROS 2 nodes',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'eha = eha_control.cli.main:main',
            'eha_sim_node = eha_sim.ros.sim_node:main',
            'eha_controller_node = eha_control.ros.controller_node:main',
            'eha_reference_node = eha_control.ros.reference_node:main',
            'eha_recorder_node = eha_control.ros.recorder_node:main',
            'eha_driver_node = eha_sim.ros.driver_node:main',
            'eha_emulator = eha_sim.device.emulator:main',
            'eha_composed = eha_sim.ros.composed:main',
        ],
    },
)
