import os
from glob import glob

from setuptools import setup

package_name = 'imu_driver'

setup(
    name=package_name,
    version='0.1.0',
    packages=['imu_driver', 'imu_driver.firmware', 'imu_driver.simulation'],
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml', 'README.md']),
        (os.path.join('share', package_name, 'config'), glob('config/*')),
        (os.path.join('share', package_name, 'launch'), glob('launch/*.launch.py')),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='marcha developers',
    maintainer_email='marcha@example.org',
    description=('CAN protocol (codec shared with the MicroPython firmware), Pyboard firmware, per-segment '
                 'CAN-to-sensor_msgs/Imu bridge nodes, the simulated rig, and SD-card and Xsens MT Manager '
                 'import for marcha.'),
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [
            'can_bridge = imu_driver._console:can_bridge',
            'pyboard_sim = imu_driver._console:pyboard_sim',
            'import_sdlog = imu_driver._console:import_sdlog',
            'import_xsens = imu_driver._console:import_xsens',
        ],
    },
)
