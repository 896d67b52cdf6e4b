"""estimator_node's parameters: the params file, bad values, the declared schema."""
from __future__ import annotations

import dataclasses
import os
import subprocess
import sys

import pytest
import rclpy
import yaml

from bcmhe_ros.core.settings import EstimatorSettings
from bcmhe_ros.eval.evaluation import settings_for_scenario
from bcmhe_ros.ros.estimator_node import EstimatorNode
from bcmhe_ros.ros.parameters import NODE_PARAMETERS
from sim_ros import load_scenario
from support import REPO


@pytest.mark.parametrize('args, name', [(['-p', 'horizon:=0'], 'horizon'),
                                        (['-p', 'dt_vis:=0.105'], 'dt_vis'),
                                        (['-p', 'wheel_separation:=1'], 'wheel_separation'),
                                        (['-p', 'ellipse_sigma:=-1.0'], 'ellipse_sigma')])
def test_bad_parameter_stops_the_node(args, name):
    result = subprocess.run(
        [sys.executable, '-m', 'bcmhe_ros.ros.estimator_node', '--ros-args', *args],
        cwd=REPO, env=dict(os.environ), capture_output=True, text=True, timeout=60)
    out = result.stdout + result.stderr
    assert result.returncode != 0, out
    fatal = [line for line in out.splitlines() if 'FATAL' in line]
    assert fatal and name in fatal[0], out


def test_params_file_matches_the_settings_defaults():
    """config/estimator.yaml sets every parameter, with the right type and the default value
    of EstimatorSettings (so the YAML, the node and the Python API cannot drift apart)."""
    with open(REPO / 'config' / 'estimator.yaml', encoding='utf-8') as f:
        params = yaml.safe_load(f)['bcmhe_estimator']['ros__parameters']
    names = {f.name for f in dataclasses.fields(EstimatorSettings)}
    assert names <= set(params), f'missing in the YAML: {sorted(names - set(params))}'
    assert set(params) - names == {p.name for p in NODE_PARAMETERS} | {'use_sim_time'}
    for f in dataclasses.fields(EstimatorSettings):
        default = list(f.default) if isinstance(f.default, tuple) else f.default
        assert params[f.name] == default and type(params[f.name]) is type(default), f.name
    for p in NODE_PARAMETERS:
        assert params[p.name] == p.default and type(params[p.name]) is type(p.default), p.name


def test_params_file_is_accepted():
    """The node starts with config/estimator.yaml (ROS parses it with its own types)."""
    ctx_args = ['--ros-args', '--params-file', str(REPO / 'config' / 'estimator.yaml')]
    ctx = rclpy.Context()
    rclpy.init(context=ctx, args=ctx_args)
    try:
        node = EstimatorNode(context=ctx)
        assert node.settings == EstimatorSettings()
        assert node.settings == settings_for_scenario(load_scenario('circle'))
        declared = {f.name for f in dataclasses.fields(node.settings)}
        assert declared <= set(node._parameters)
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)


def test_every_parameter_is_declared_read_only_with_its_description_and_range():
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    try:
        node = EstimatorNode(context=ctx)
        for name in ('horizon', 'r_vis', 'chunk_size', 'map_frame', 'stall_timeout'):
            d = node.describe_parameter(name)
            assert d.read_only and d.description and d.additional_constraints, name
        assert node.describe_parameter('horizon').additional_constraints == 'an integer >= 1'
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)
