"""The one parameter schema of ``estimator_node``, read by the node, ``run_bag`` and the main job.

Parameters are every ``EstimatorSettings`` field (``core.settings``: description and valid
range in the field metadata) plus the node-only parameters of :data:`NODE_PARAMETERS`. All are
read-only and typed as ROS types them (``1`` is an integer, ``1.0`` a float, ``[0.001, 0.001]``
a float list). One set of checks (:func:`resolve`) turns the values into settings and node
parameters, wherever they come from: declared parameters of the live node, a params file plus
``-p`` overrides for ``run_bag``, or the main job's command line (:func:`overrides_args`).
"""
from __future__ import annotations

import dataclasses
import math
import re
from dataclasses import dataclass
from typing import Any, Callable, Optional, Sequence

import yaml

from ..core.settings import PROFILES, EstimatorSettings, describe
from .topics import ESTIMATOR_NODE


class ParameterError(ValueError):
    """A bad parameter or params file; str() names it."""


@dataclass(frozen=True)
class NodeParameter:
    """A parameter of the node that is not an estimator setting."""

    name: str
    default: Any
    doc: str
    check: Callable[[Any], bool]
    constraint: str           # the valid values in words (for errors and descriptors)


def _finite_at_least(low: float, strict: bool) -> Callable[[Any], bool]:
    return lambda v: math.isfinite(v) and (v > low if strict else v >= low)


NODE_PARAMETERS = (
    NodeParameter('map_frame', 'map', 'Frame of the estimates (the known initial pose, '
                  'REP-105).', bool, 'not empty'),
    NodeParameter('base_frame', 'base_link', 'Body frame expected on wheel_speeds and bearings '
                  '(REP-103).', bool, 'not empty'),
    NodeParameter('path_max_length', 0, 'Poses kept in bcmhe/path (0 = all).',
                  lambda v: v >= 0, '>= 0'),
    NodeParameter('ellipse_sigma', 2.0, 'k of the k-sigma landmark ellipses in bcmhe/landmarks; '
                  'in 2D the k-sigma ellipse holds 1 - exp(-k^2/2) of the mass (2.0: 86.5%).',
                  _finite_at_least(0.0, True), '> 0'),
    NodeParameter('visualization_period', 0.0, 'bcmhe/path and bcmhe/landmarks: 0.0 = after '
                  'every tick; T > 0 = at most every T s (wall time; run_bag: stamp time, and '
                  'always the last estimate), which keeps a node fed faster than real time '
                  'from spending its time on markers.',
                  _finite_at_least(0.0, False), '>= 0'),
    NodeParameter('visualization_budget', 0.2, 'When the node is behind (a message waited '
                  'longer than dt_vis in the queue, or bearing frames wait), bcmhe/path and '
                  'bcmhe/landmarks take at most this fraction of wall time; the newest estimate '
                  'is drawn once the budget allows (a 20,000-landmark map is a 9 MB array).',
                  lambda v: math.isfinite(v) and 0.0 < v <= 1.0, '> 0 and <= 1'),
    NodeParameter('diagnostics_period', 1.0, 'Period of /diagnostics [s, wall time].',
                  _finite_at_least(0.0, True), '> 0'),
    NodeParameter('stall_timeout', 2.0, 'If no tick completes for this long [s, wall] while '
                  'bearing frames wait and the streams it waits for delivered nothing for this '
                  'long, confirmed at the next diagnostics period (queued messages are taken '
                  'first), the missing data is given up for lost and the waiting ticks run '
                  '(TickAssembler.flush); 0 = wait forever.',
                  _finite_at_least(0.0, False), '>= 0'),
)
NODE_DEFAULTS = {p.name: p.default for p in NODE_PARAMETERS}
COMMON_PARAMETERS = {'use_sim_time': False}
"""Parameters every ROS node has; accepted in a params file."""


def ros_default(value):
    """The ROS parameter default of a settings default (tuples become float lists)."""
    if isinstance(value, tuple):
        return [float(v) for v in value]
    return value


def settings_defaults() -> dict:
    return {f.name: f.default for f in dataclasses.fields(EstimatorSettings)}


def schema() -> list:
    """(name, ROS default, description, constraint) of every parameter, settings first."""
    rows = [(f.name, ros_default(f.default), f.metadata['doc'], describe(f))
            for f in dataclasses.fields(EstimatorSettings)]
    rows += [(p.name, p.default, p.doc, p.constraint) for p in NODE_PARAMETERS]
    return rows


# --- types ------------------------------------------------------------------------------------
TYPE_HINTS = {bool: 'true or false', int: 'an integer', float: 'a float (write 1.0, not 1)',
              str: 'a string', tuple: 'a list of floats (write [0.0, 1.0])',
              list: 'a list of floats (write [0.0, 1.0])'}


def type_ok(value, default) -> bool:
    """Has ``value`` the ROS type of ``default`` (as rclpy would accept it)?"""
    if isinstance(default, bool):
        return isinstance(value, bool)
    if isinstance(default, int):
        return isinstance(value, int) and not isinstance(value, bool)
    if isinstance(default, float):
        return isinstance(value, float)
    if isinstance(default, str):
        return isinstance(value, str)
    if isinstance(default, (tuple, list)):
        return isinstance(value, list) and all(isinstance(v, float) for v in value)
    return True


def check_type(name: str, value, default):
    if not type_ok(value, default):
        raise ParameterError(f'parameter {name!r} must be {TYPE_HINTS[type(default)]}, '
                             f'got {value!r}')


# --- values -> settings -----------------------------------------------------------------------
def resolve(values: dict) -> tuple[EstimatorSettings, dict]:
    """(settings, node parameters) from typed values of any subset of the schema (defaults
    for the rest); ParameterError names every bad value."""
    defaults = settings_defaults()
    node = dict(NODE_DEFAULTS)
    node.update({n: v for n, v in values.items() if n in NODE_DEFAULTS})
    errors = [f'parameter {p.name!r} must be {p.constraint}, got {node[p.name]!r}'
              for p in NODE_PARAMETERS if not p.check(node[p.name])]
    if errors:
        raise ParameterError('; '.join(errors))
    try:
        settings = EstimatorSettings.from_mapping({n: v for n, v in values.items()
                                                   if n in defaults})
    except ValueError as e:
        raise ParameterError(f'bad parameter: {e}') from None
    return settings, node


# --- params files and -p overrides (run_bag, main job) ----------------------------------------
class _RosYamlLoader(yaml.SafeLoader):
    """YAML as ROS 2 parameters read it: also ``1e-5`` (no dot) is a float (PyYAML's YAML 1.1
    resolver would make it a string; rcl reads it with strtod)."""


_RosYamlLoader.add_implicit_resolver(
    'tag:yaml.org,2002:float',
    re.compile(r'^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9_]+)[eE][-+]?[0-9]+$'),
    list('-+0123456789.'))


def ros_value(text: str):
    """A ``-p name:=value`` value typed as ROS types it."""
    try:
        return yaml.load(text, Loader=_RosYamlLoader)
    except yaml.YAMLError:
        return text


def params_file_section(path: str, node_name: str = ESTIMATOR_NODE) -> dict:
    """The ``ros__parameters`` of ``node_name`` (and ``/**``) in a ROS 2 params file."""
    try:
        with open(path, encoding='utf-8') as f:
            data = yaml.load(f, Loader=_RosYamlLoader)
    except OSError as e:
        raise ParameterError(f'--params-file {path}: {e.strerror}') from None
    except yaml.YAMLError as e:
        raise ParameterError(f'--params-file {path}: not YAML: {e}') from None
    values, found = {}, False
    for key in ('/**', node_name, '/' + node_name):      # the node's own section wins
        section = data.get(key) if isinstance(data, dict) else None
        if isinstance(section, dict) and isinstance(section.get('ros__parameters'), dict):
            values.update(section['ros__parameters'])
            found = True
    if not found:
        raise ParameterError(f'--params-file {path}: no {node_name}: ros__parameters section')
    return values


def parse_overrides(items: Sequence[str]) -> dict:
    out = {}
    for item in items:
        name, sep, text = item.partition(':=')
        if not sep or not name.strip():
            raise ParameterError(f'-p {item!r}: expected name:=value')
        out[name.strip()] = ros_value(text)
    return out


def build_settings(params_file: Optional[str] = None, profile_name: Optional[str] = None,
                   overrides: Sequence[str] = ()) -> tuple[EstimatorSettings, dict, list]:
    """(settings, node parameters, names ignored as unknown); ParameterError names a bad one.

    Order: EstimatorSettings defaults, then the params file, then the profile's changes,
    then the ``-p`` overrides."""
    defaults = settings_defaults()
    known_node = {**NODE_DEFAULTS, **COMMON_PARAMETERS}
    from_file = params_file_section(params_file) if params_file else {}
    from_cli = parse_overrides(overrides)
    unknown = sorted(n for n in {**from_file, **from_cli}
                     if n not in defaults and n not in known_node
                     and not n.startswith('qos_overrides.'))
    for name, value in [*from_file.items(), *from_cli.items()]:
        if name in defaults:
            check_type(name, value, defaults[name])
        elif name in known_node:
            check_type(name, value, known_node[name])
    values = {n: v for n, v in from_file.items() if n in defaults or n in NODE_DEFAULTS}
    if profile_name is not None:
        if profile_name not in PROFILES:
            raise ParameterError(f'--profile {profile_name!r}: known profiles are '
                                 f'{", ".join(PROFILES)}')
        values.update(PROFILES[profile_name])
    values.update({n: v for n, v in from_cli.items() if n in defaults or n in NODE_DEFAULTS})
    settings, node = resolve(values)
    return settings, node, unknown


# --- settings -> command line (main job) ------------------------------------------------------
def ros_literal(value) -> str:
    """A ``-p name:=value`` value that ROS parses back to exactly ``value``, with its type:
    floats always carry a '.' (``1.0e-05``, not ``1e-05``: YAML 1.1 readers would see a
    string), float lists are ``[a,b]``."""
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        text = repr(value)
        if 'e' in text and '.' not in text.split('e')[0]:
            mantissa, exponent = text.split('e')
            text = f'{mantissa}.0e{exponent}'
        elif text.isdigit() or (text[0] == '-' and text[1:].isdigit()):
            text += '.0'
        return text
    if isinstance(value, (tuple, list)):
        return '[' + ','.join(ros_literal(float(v)) for v in value) + ']'
    return str(value)


def changed_settings(settings: EstimatorSettings, base: EstimatorSettings) -> dict:
    """The EstimatorSettings fields of ``settings`` whose value differs from ``base``."""
    return {f.name: getattr(settings, f.name) for f in dataclasses.fields(settings)
            if getattr(settings, f.name) != getattr(base, f.name)}


def overrides_args(changes: dict) -> list[str]:
    """``-p name:=value`` arguments for ``changes``."""
    args = []
    for name, value in changes.items():
        args += ['-p', f'{name}:={ros_literal(value)}']
    return args
