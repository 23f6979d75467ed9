from glob import glob

from setuptools import find_packages, setup

package_name = "passcoord_ros"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    package_data={package_name: ["wire/fastdds_profile.xml", "wire/fastdds_localhost.xml",
                                 "wire/fastdds_profile_localhost.xml"]},
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/config", glob("config/*.yaml")),
        ("share/" + package_name + "/config/graphs", glob("config/graphs/*.yaml")),
        ("share/" + package_name + "/config/foxglove", glob("config/foxglove/*.json")),
        ("share/" + package_name + "/launch", glob("launch/*.launch.py")),
    ],
    install_requires=["setuptools"],
    zip_safe=False,
    maintainer="passcoord_ros maintainers",
    maintainer_email="maintainers@passcoord.invalid",
    description="Passivity-based distributed optimal coordination (Tang & Yi) on ROS 2",
    license="Apache-2.0",
    python_requires=">=3.10",
    entry_points={
        "console_scripts": [
            "passcoord = passcoord_ros.cli:main",
            "agent_node = passcoord_ros.nodes.entry:agent_node",
            "monitor_node = passcoord_ros.nodes.entry:monitor_node",
            "plant_node = passcoord_ros.nodes.entry:plant_node",
            "bag_node = passcoord_ros.nodes.entry:bag_node",
            "foxglove_node = passcoord_ros.nodes.entry:foxglove_node",
        ],
    },
)
