import os
from glob import glob

from setuptools import setup

package_name = 'validation'

setup(
    name=package_name,
    version='0.1.0',
    packages=['validation'],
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
    description=('Record, replay and reprocess marcha sessions as rosbag2 MCAP bags; compare joint angles '
                 'against optical motion capture; the simulated-rig demo.'),
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [
            'record = validation._console:record',
            'play = validation._console:play',
            'reprocess = validation._console:reprocess',
            'repair = validation._console:repair',
            'compare = validation._console:compare',
            'study = validation._console:study',
            'demo = validation._console:demo',
            'graph = validation._console:graph',
            'export = validation._console:export',
        ],
    },
)
