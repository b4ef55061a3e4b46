import os
from glob import glob

from setuptools import setup

package_name = 'marcha_bringup'

setup(
    name=package_name,
    version='0.1.0',
    packages=['marcha_bringup'],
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
    description=('Launch files for the whole marcha rig, the diagnostics analyzers, and the writer of the '
                 'nodes\' parameters files.'),
    license='Apache-2.0',
    tests_require=['pytest'],
)
