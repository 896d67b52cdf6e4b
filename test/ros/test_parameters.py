"""The one parameter schema: every setting and node parameter, typed and checked once."""
from __future__ import annotations

import dataclasses

import pytest

from bcmhe_ros.core.settings import PROFILES, EstimatorSettings, profile
from bcmhe_ros.eval.evaluation import settings_for_scenario
from bcmhe_ros.ros import parameters
from bcmhe_ros.ros.parameters import (NODE_PARAMETERS, ParameterError, build_settings,
                                      changed_settings, resolve, ros_literal, ros_value)
from sim_ros import load_scenario
from support import REPO


def test_schema_lists_every_setting_and_node_parameter_with_a_description():
    rows = parameters.schema()
    names = [r[0] for r in rows]
    assert names == [f.name for f in dataclasses.fields(EstimatorSettings)] + \
        [p.name for p in NODE_PARAMETERS]
    assert len(set(names)) == len(names)
    for name, default, doc, constraint in rows:
        assert doc and constraint, name
        assert not isinstance(default, tuple), name           # ROS takes lists


def test_resolve_checks_node_parameters_and_settings_in_one_place():
    settings, node = resolve({'horizon': 5, 'map_frame': 'odom'})
    assert settings == EstimatorSettings(horizon=5) and node['map_frame'] == 'odom'
    with pytest.raises(ParameterError, match='diagnostics_period'):
        resolve({'diagnostics_period': 0.0})
    with pytest.raises(ParameterError, match="'map_frame' must be not empty"):
        resolve({'map_frame': ''})
    with pytest.raises(ParameterError, match='horizon'):
        resolve({'horizon': 0})


def test_params_file_and_profiles():
    params = REPO / 'config' / 'estimator.yaml'
    settings, node, unknown = build_settings(str(params))
    assert settings == EstimatorSettings() and unknown == []
    assert node['map_frame'] == 'map' and node['path_max_length'] == 0
    consistent, _, _ = build_settings(str(params), 'consistent', ['horizon:=5'])
    assert consistent == profile('consistent', horizon=5)


def test_bad_params_file_names_the_key(tmp_path):
    params = REPO / 'config' / 'estimator.yaml'
    bad = tmp_path / 'bad.yaml'
    bad.write_text(params.read_text().replace('dt_vis: 0.1 ', 'dt_vis: 1 '))
    with pytest.raises(ParameterError, match='dt_vis'):
        build_settings(str(bad))
    with pytest.raises(ParameterError, match='no bcmhe_estimator'):
        bad.write_text('other_node:\n  ros__parameters: {}\n')
        build_settings(str(bad))


def test_ros_literals_round_trip():
    """main_job passes settings as -p values; ROS (and run_bag) must read them back exactly."""
    for scenario in ('circle', 'straight', 'snake'):
        for name in PROFILES:
            s = settings_for_scenario(load_scenario(scenario), name)
            for f in dataclasses.fields(s):
                value = getattr(s, f.name)
                back = ros_value(ros_literal(value))
                expected = list(value) if isinstance(value, tuple) else value
                assert back == expected and type(back) is type(expected), (f.name, value)
    assert ros_literal(1e-5) == '1.0e-05' and ros_literal(2.0) == '2.0'
    assert changed_settings(profile('anchored'), EstimatorSettings()) == {}
    assert changed_settings(profile('paper'), EstimatorSettings()) == \
        {'method': 'bcd', 'horizon': 10, 'motion_links': 'inertial'}
