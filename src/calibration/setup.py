import os
from glob import glob

from setuptools import setup

package_name = 'calibration'

setup(
    name=package_name,
    version='0.1.0',
    packages=['calibration'],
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
    description=('Sensor calibration (six-position) per board and anatomical sensor-to-segment calibration '
                 'per session for marcha.'),
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [
            'calibration_node = calibration._console:calibration_node',
            'sensor_calibration = calibration._console:sensor_calibration',
        ],
    },
)
