"""setuptools script of the ament_python package bcmhe_ros (built by colcon)."""
import os
from glob import glob

from setuptools import find_packages, setup

package_name = 'bcmhe_ros'

# The executables of `ros2 run bcmhe_ros <exe>`, installed to lib/bcmhe_ros/ (setup.cfg).
# A plain literal list: test/test_packaging.py reads it with `ast`, without running setup().
CONSOLE_SCRIPTS = [
    'sim_node = sim_ros.sim_node:main',
    'estimator_node = bcmhe_ros.ros.estimator_node:main',
    'record = bcmhe_ros.bag.record:main',
    'replay = bcmhe_ros.bag.replay:main',
    'run_bag = bcmhe_ros.bag.run_bag:main',
    'main_job = bcmhe_ros.eval.main_job:main',
    'demo = bcmhe_ros.eval.demo:main',
    'benchmark = bcmhe_ros.eval.benchmark:main',
]

# README.md is installed only once it exists, so the build does not break before it is written.
share_docs = [p for p in ['README.md'] if os.path.isfile(p)]

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'test.*']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml'] + share_docs),
        ('share/' + package_name + '/config', sorted(glob('config/*.yaml'))),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='bcmhe developers',
    maintainer_email='bcmhe-dev@example.com',
    description=(
        '2D VIO landmark SLAM with the distributed block-coordinate MHE of Flayac & Shames'
    ),
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={'console_scripts': CONSOLE_SCRIPTS},
)
