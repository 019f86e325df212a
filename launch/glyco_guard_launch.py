"""Launch the glyco_guard graph with a full ROS 2 install: `ros2 launch glyco_guard glyco_guard_launch.py`.

Reads the same config as `glyco-guard run` (config/glyco_guard.yaml + config/<scenario>.yaml, merged
the same way) and gives every node the merged parameters. Arguments: scenario (default smoke, as `glyco-guard run`),
namespace (default perfusion), mode (lockstep | realtime), out (run folder for the bag and the
adaptor state), key_file (the message-authentication key, `glyco-guard key new PATH`; default: a
new key for this launch in a private temporary directory, removed at exit; docs/security.md). The
key reaches the plant, filter and adaptor as a path in $GLYCO_GUARD_KEY_FILE. The scenario executor and the start trigger are glyco-guard's: in lockstep, start
the plant with `ros2 service call /perfusion/perfusion_sim/start std_srvs/srv/Trigger` and, for the
scenario events, run `glyco-guard run` instead (it also shows progress and writes the report).
"""
import argparse
import atexit
import json
import shutil
import tempfile
from pathlib import Path

import yaml
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from glyco_guard.params.config import DEFAULT_SCENARIO, load_config, scenario_file
from glyco_guard.proc.graph_names import NODES
from glyco_guard.run.keys import KEYED_NODES
from glyco_guard.run.plan import node_params
from glyco_ros.message_auth import ENV_KEY_FILE, read_key_file, write_key_file
from glyco_ros.param_table import MODE



def _nodes(context):
    scenario = LaunchConfiguration("scenario").perform(context)
    out = Path(LaunchConfiguration("out").perform(context))
    out.mkdir(parents=True, exist_ok=True)
    args = argparse.Namespace(mode=LaunchConfiguration("mode").perform(context), seed=None,
                              samples=None, time_scale=1.0)
    gen = node_params(load_config(scenario_file(scenario)), args, out)
    params = Path(tempfile.mkdtemp()) / "params.yaml"
    params.write_text(yaml.safe_dump(json.loads(json.dumps(gen["file"])), sort_keys=False))
    ns = LaunchConfiguration("namespace").perform(context)
    key = LaunchConfiguration("key_file").perform(context)
    if not key:                      # a key of this launch alone, as `glyco-guard run` makes one
        key_dir = tempfile.mkdtemp(prefix="glyco-guard-key-")
        atexit.register(shutil.rmtree, key_dir, True)
        key = str(write_key_file(Path(key_dir) / "launch.key"))
    read_key_file(key)               # refused here (mode, content), naming the file
    # each node's executable is named as the node (setup.py console_scripts)
    return [Node(package="glyco_guard", executable=name, name=name, namespace=ns,
                 parameters=[str(params)], output="screen",
                 additional_env={ENV_KEY_FILE: key} if name in KEYED_NODES else {})
            for name in NODES if gen["adaptor"] or name != "margin_adaptor"]


def generate_launch_description():
    return LaunchDescription([
        DeclareLaunchArgument("scenario", default_value=DEFAULT_SCENARIO),
        DeclareLaunchArgument("namespace", default_value="perfusion"),
        DeclareLaunchArgument("mode", default_value=MODE.default),
        DeclareLaunchArgument("out", default_value="runs/launch"),
        DeclareLaunchArgument("key_file", default_value=""),
        OpaqueFunction(function=_nodes),
    ])
