"""The graph's one table of topics and types (glyco_ros/graph_topics.py) and how a foreign-typed
endpoint is named."""
from types import SimpleNamespace

import pytest

from glyco_ros import graph_topics
from glyco_ros.graph_topics import conflicts, declared_type, declared_writer, own, type_name


def info(node, topic_type, ns="/perfusion"):
    return SimpleNamespace(node_name=node, node_namespace=ns, topic_type=topic_type)


def test_the_table_is_fully_qualified_in_the_namespace():
    assert declared_type("/perfusion/u_applied", "/perfusion") == "sensor_msgs/msg/JointState"
    assert declared_type("/diagnostics", "/perfusion/") == "diagnostic_msgs/msg/DiagnosticArray"
    assert declared_type("/perfusion/elsewhere", "/perfusion") is None
    assert declared_type("/other/u_applied", "/perfusion") is None


def test_each_per_sample_topic_has_its_writer_node_and_the_global_ones_none():
    assert declared_writer("/perfusion/measurement", "/perfusion/") == "/perfusion/perfusion_sim"
    assert declared_writer("/perfusion/u_desired", "/perfusion") == "/perfusion/controller"
    assert declared_writer("/perfusion/safety_filter/status", "/perfusion") == "/perfusion/safety_filter"
    assert declared_writer("/diagnostics", "/perfusion") is None      # every node writes it
    assert declared_writer("/other/measurement", "/perfusion") is None
    assert set(graph_topics.WRITERS) <= set(graph_topics.NAMESPACED)


def test_the_table_names_real_message_classes():
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64
    assert type_name(JointState) == graph_topics.NAMESPACED["u_applied"]
    assert type_name(Float64) == graph_topics.NAMESPACED["u_desired"]
    from audit_recorder.bag_writer import TYPESTORE
    assert all(t in TYPESTORE.fielddefs for t in graph_topics.topic_types("/perfusion").values())


def test_a_foreign_typed_endpoint_is_named_with_its_node_and_both_types():
    pubs = [info("safety_filter", "sensor_msgs/msg/JointState"), info("old", "std_msgs/msg/Float64"),
            info("old", "std_msgs/msg/Float64")]
    subs = [info("perfusion_sim", "sensor_msgs/msg/JointState"), info("echo", "std_msgs/msg/String", "/")]
    declared = "sensor_msgs/msg/JointState"
    assert conflicts("/perfusion/u_applied", declared, pubs, subs) == [
        "node /perfusion/old publishes /perfusion/u_applied as std_msgs/msg/Float64, the graph "
        "expects sensor_msgs/msg/JointState",
        "node /echo subscribes /perfusion/u_applied as std_msgs/msg/String, the graph expects "
        "sensor_msgs/msg/JointState"]
    assert [i.node_name for i in own(pubs, declared)] == ["safety_filter"]
    assert own(pubs, None) == pubs and conflicts("/x", None, pubs) == []


def test_u_desired_is_declared_as_the_run_configures_it():
    """The controller's answer comes as it is sent (issue #25): the run's configured type is the
    graph's, for every reader that subscribes by the table."""
    assert declared_type("/perfusion/u_desired", "/perfusion") == "std_msgs/msg/Float64"
    assert declared_type("/perfusion/u_desired", "/perfusion", "JointState") == "sensor_msgs/msg/JointState"
    types = graph_topics.topic_types("/perfusion", "std_msgs/msg/Float64MultiArray")
    assert types["/perfusion/u_desired"] == "std_msgs/msg/Float64MultiArray"
    assert types["/perfusion/u_applied"] == "sensor_msgs/msg/JointState"        # the rest unchanged
    with pytest.raises(ValueError, match="u_desired_type: must be one of"):
        graph_topics.u_desired_type_of("Float32")


def test_the_run_hands_the_configured_type_to_the_filter_and_the_recorder(tmp_path):
    from glyco_guard.params.config import load_config, scenario_file
    from glyco_guard.run.plan import node_params, u_desired_type
    cfg = load_config(scenario_file("smoke"))
    args = SimpleNamespace(seed=None, samples=10, mode="realtime", time_scale=0.001,
                           controller_type="JointState", answer_settle=0.04)
    gen = node_params(cfg, args, tmp_path)
    sf = gen["file"]["/**/safety_filter"]["ros__parameters"]
    assert sf["u_desired_type"] == u_desired_type(gen) == "sensor_msgs/msg/JointState"
    assert sf["answer_settle_s"] == 0.04
    assert sf["answer_deadline_s"] == 0.075          # a quarter of the plant's 0.3 s period
    lockstep = node_params(cfg, SimpleNamespace(seed=None, samples=10, mode="lockstep",
                                                time_scale=1.0), tmp_path)
    assert u_desired_type(lockstep) == "std_msgs/msg/Float64"
    assert "answer_deadline_s" not in lockstep["file"]["/**/safety_filter"]["ros__parameters"]


def test_another_type_with_our_own_controller_is_refused_naming_the_remedy():
    from glyco_guard.run.plan import ControllerTypeError, _check_controller_type
    cfg = {"safety_filter": {}}
    mine = SimpleNamespace(controller_type="JointState", controller_cmd=None)
    with pytest.raises(ControllerTypeError, match="--controller-cmd"):
        _check_controller_type(mine, cfg, ("controller", "safety_filter"))
    _check_controller_type(SimpleNamespace(controller_type="JointState", controller_cmd="x"), cfg,
                           ("controller",))
    _check_controller_type(mine, cfg, ("safety_filter",))        # started by the user
    _check_controller_type(SimpleNamespace(controller_type=None, controller_cmd=None), cfg,
                           ("controller",))
