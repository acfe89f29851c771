from glob import glob

from setuptools import find_packages, setup

package_name = 'cross_pcr_ros'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'test.*']),
    # The shipped checkpoint of the learned backend and its recorded SHA-256.
    package_data={'cross_pcr_ros.model': ['weights/*.pt', 'weights/*.sha256']},
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml', 'LICENSE']),
        ('share/' + package_name + '/config', glob('config/*')),
        ('share/' + package_name + '/launch', glob('launch/*.launch.py')),
    ],
    install_requires=['setuptools', 'numpy', 'scipy', 'PyYAML'],
    # colcon test runs pytest for a package that names it here (unittest otherwise, which
    # finds none of test/), as the ament_python template of Jazzy does.
    extras_require={'test': ['pytest']},
    zip_safe=False,
    maintainer='cross_pcr_ros maintainers',
    maintainer_email='maintainers@cross-pcr-ros.invalid',
    description='Cross-source point cloud registration (Cross-PCR) with a ROS 2 registrar node.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'registrar = cross_pcr_ros.ros.node:main',
            'cross-pcr = cross_pcr_ros.cli:main',
        ],
    },
)
