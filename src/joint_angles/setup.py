import os
from glob import glob

from setuptools import setup

package_name = 'joint_angles'

setup(
    name=package_name,
    version='0.1.0',
    packages=['joint_angles'],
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
    description=('Hip, knee and ankle angles (Grood & Suntay JCS) from segment orientations, published live '
                 'as sensor_msgs/JointState for marcha.'),
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [
            'joint_angle_node = joint_angles._console:joint_angle_node',
            'example_controller = joint_angles._console:example_controller',
        ],
    },
)
