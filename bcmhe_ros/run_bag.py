"""``run_bag``: run the estimator over the measurements of an MCAP bag, offline, without DDS.

    run_bag INPUT.mcap [-o OUTPUT.mcap] [--params-file config/estimator.yaml]
            [--profile paper|consistent] [-p name:=value ...]

Reads ``/wheel_speeds``, ``/inertial_delta`` and ``/bearings`` (``mcap_io.read_messages``, in
log-time order; a truncated bag is read up to its last complete chunk), converts them with
``conversions`` exactly as ``estimator_node`` does, feeds a ``TickAssembler`` and, at the end of
the data, ``flush()``es it (the live node does that after ``stall_timeout``). Every estimate's
messages come from ``estimate_messages.EstimateOutputs``, the code the live node publishes
with, so for the same input the messages are byte-identical to the node's: ``/bcmhe/pose``
per tick; ``/bcmhe/path`` and ``/bcmhe/landmarks`` after every input that produced ticks
(the node with ``visualization_period`` 0.0; the throttled mode depends on wall time and is
not reproduced). At the end one ``/diagnostics`` status (``bcmhe_estimator: inputs and
ticks``, hardware_id ``run_bag``) with the counters.

OUTPUT (default: INPUT with ``.estimates.mcap``) holds those four topics with the types and
offered QoS of the live node (``estimate_messages.OUTPUT_TOPICS``) and a copy of
``/ground_truth/pose`` and ``/ground_truth/landmarks`` when the input has them, so it can be
scored on its own (``bag_evaluation``). Times: **log_time = publish_time = the header stamp
(simulation time)** for every message of OUTPUT, estimates and truth alike: an offline run has
no meaningful wall time, and sim time makes OUTPUT comparable with any recording by stamp.

Deterministic: the same INPUT and settings give the same OUTPUT, message for message (no wall
time anywhere: chunks close by size only, and the tick latencies in ``/diagnostics`` are
written as ``nan`` unless ``--with-latency``; they are printed either way). Not always byte for
byte: rclpy's CDR serializer leaves alignment padding uninitialised (e.g. in ``nav_msgs/Path``
after each pose's ``frame_id``), so only those padding bytes may differ between runs.

Settings: the EstimatorSettings fields of ``bcmhe_estimator: ros__parameters`` in
``--params-file`` (default: none, i.e. the EstimatorSettings defaults), then the changes of
``--profile``, then ``-p`` overrides. Values are typed as ROS types them (YAML; ``1`` is an
integer, ``1.0`` a float, ``[0.001, 0.001]`` a float list) and must have the parameter's type,
as for the node. The node parameters ``map_frame``, ``base_frame``, ``path_max_length`` and
``ellipse_sigma`` shape the messages and are applied; the other node parameters are accepted
and ignored; unknown names are reported and ignored. A bad value exits with status 2 and a
message naming the parameter.

Exit status: 0 = done; 1 = unreadable input or no estimate; 2 = bad arguments or parameters.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import re
import sys
from typing import Optional, Sequence

import numpy as np
import yaml

from . import conversions as conv
from . import qos
from .bag_evaluation import TRUTH_LANDMARKS_TOPIC, TRUTH_POSE_TOPIC, evaluate_bag, format_summary
from .estimate_messages import DIAGNOSTICS_TOPIC, LANDMARKS_TOPIC, OUTPUT_TOPICS, PATH_TOPIC, \
    POSE_TOPIC, EstimateOutputs
from .estimator_node import NODE_NAME, NODE_PARAMETERS
from .mcap_io import McapWriter, read_messages, topics_and_types
from .settings import PROFILES, EstimatorSettings
from .tick_assembler import TickAssembler

MEASUREMENT_TOPICS = {
    '/wheel_speeds': 'sensor_msgs/msg/JointState',
    '/inertial_delta': 'geometry_msgs/msg/PoseWithCovarianceStamped',
    '/bearings': 'sensor_msgs/msg/PointCloud2',
}
TRUTH_TOPICS = {
    TRUTH_POSE_TOPIC: ('geometry_msgs/msg/PoseStamped', qos.GROUND_TRUTH_POSE),
    TRUTH_LANDMARKS_TOPIC: ('sensor_msgs/msg/PointCloud2', qos.GROUND_TRUTH_MAP),
}
APPLIED_NODE_PARAMETERS = ('map_frame', 'base_frame', 'path_max_length', 'ellipse_sigma')
EXTRA_NODE_PARAMETERS = {'use_sim_time': False}
"""Parameters every ROS node has; accepted in a params file and ignored."""
HARDWARE_ID = 'run_bag'


class ParameterError(ValueError):
    """A bad parameter or params file; str() names it."""


# --- ROS-typed values ---------------------------------------------------------------------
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


_HINTS = {bool: 'true or false', int: 'an integer', float: 'a float (write 1.0, not 1)',
          str: 'a string', tuple: 'a list of floats (write [0.0, 1.0])'}


def _type_ok(value, default) -> bool:
    if isinstance(default, bool):
        return isinstance(value, bool)
    if isinstance(default, int):
        return isinstance(value, int) and not isinstance(value, bool)
    if isinstance(default, float):
        return isinstance(value, float)
    if isinstance(default, str):
        return isinstance(value, str)
    if isinstance(default, tuple):
        return isinstance(value, list) and all(isinstance(v, float) for v in value)
    return True


def _check_type(name: str, value, default):
    if not _type_ok(value, default):
        raise ParameterError(f'parameter {name!r} must be {_HINTS[type(default)]}, '
                             f'got {value!r}')


def _params_file_section(path: str) -> dict:
    try:
        with open(path, encoding='utf-8') as f:
            data = yaml.load(f, Loader=_RosYamlLoader)
    except OSError as e:
        raise ParameterError(f'--params-file {path}: {e.strerror}') from None
    except yaml.YAMLError as e:
        raise ParameterError(f'--params-file {path}: not YAML: {e}') from None
    values, found = {}, False
    for key in ('/**', NODE_NAME, '/' + NODE_NAME):      # the node's own section wins
        section = data.get(key) if isinstance(data, dict) else None
        if isinstance(section, dict) and isinstance(section.get('ros__parameters'), dict):
            values.update(section['ros__parameters'])
            found = True
    if not found:
        raise ParameterError(f'--params-file {path}: no {NODE_NAME}: ros__parameters section')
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
    defaults = {f.name: f.default for f in dataclasses.fields(EstimatorSettings)}
    node_defaults = {n: d for n, (d, _) in NODE_PARAMETERS.items()}
    node_defaults.update(EXTRA_NODE_PARAMETERS)
    from_file = _params_file_section(params_file) if params_file else {}
    from_cli = parse_overrides(overrides)
    unknown = sorted(n for n in {**from_file, **from_cli}
                     if n not in defaults and n not in node_defaults
                     and not n.startswith('qos_overrides.'))
    for name, value in [*from_file.items(), *from_cli.items()]:
        if name in defaults:
            _check_type(name, value, defaults[name])
        elif name in node_defaults:
            _check_type(name, value, node_defaults[name])

    values = {n: list(d) if isinstance(d, tuple) else d for n, d in defaults.items()}
    values.update({n: v for n, v in from_file.items() if n in defaults})
    if profile_name is not None:
        if profile_name not in PROFILES:
            raise ParameterError(f'--profile {profile_name!r}: known profiles are '
                                 f'{", ".join(PROFILES)}')
        values.update(PROFILES[profile_name])
    values.update({n: v for n, v in from_cli.items() if n in defaults})
    try:
        settings = EstimatorSettings.from_mapping(values)
    except ValueError as e:
        raise ParameterError(f'bad parameter: {e}') from None

    node = dict(node_defaults)
    node.update({n: v for n, v in {**from_file, **from_cli}.items() if n in node_defaults})
    for name, ok, why in (
            ('map_frame', bool(node['map_frame']), 'must not be empty'),
            ('base_frame', bool(node['base_frame']), 'must not be empty'),
            ('path_max_length', node['path_max_length'] >= 0, 'must be >= 0'),
            ('ellipse_sigma', math.isfinite(node['ellipse_sigma'])
             and node['ellipse_sigma'] > 0, 'must be > 0')):
        if not ok:
            raise ParameterError(f'parameter {name!r} {why}, got {node[name]!r}')
    return settings, node, unknown


# --- the run ------------------------------------------------------------------------------
def default_output(path: str) -> str:
    base = path[:-len('.mcap')] if path.endswith('.mcap') else path
    return base + '.estimates.mcap'


def _settings_json(settings: EstimatorSettings) -> str:
    return json.dumps({k: list(v) if isinstance(v, tuple) else v
                       for k, v in dataclasses.asdict(settings).items()}, sort_keys=True)


def run(input_path: str, output_path: str, settings: EstimatorSettings, node: dict,
        with_latency: bool = False, log=None) -> dict:
    """Process ``input_path`` into ``output_path``; returns counts and counters."""
    log = log or (lambda line: print(f'run_bag: {line}', file=sys.stderr))
    available = topics_and_types(input_path)
    for topic, type_name in MEASUREMENT_TOPICS.items():
        if topic in available and available[topic] != type_name:
            raise ValueError(f'{input_path}: {topic} has type {available[topic]}, expected '
                             f'{type_name}')
    truth_topics = [t for t, (type_name, _) in TRUTH_TOPICS.items()
                    if available.get(t) == type_name]
    outputs = EstimateOutputs(node['map_frame'], node['path_max_length'],
                              node['ellipse_sigma'], record_latency=with_latency)
    base, mapf = node['base_frame'], node['map_frame']
    received = {t: 0 for t in MEASUREMENT_TOPICS}
    latencies = []
    last_stamp = None

    with TickAssembler(settings, log=log) as assembler, \
            McapWriter(output_path, flush_interval_s=None) as writer:
        writer.add_metadata('bcmhe_ros', {'producer': 'bcmhe_ros.run_bag',
                                          'input': os.path.basename(input_path),
                                          'settings': _settings_json(settings)})
        for topic, (type_name, profile) in OUTPUT_TOPICS.items():
            writer.add_topic(topic, type_name, profile)
        for topic in truth_topics:
            writer.add_topic(topic, *TRUTH_TOPICS[topic])

        def emit(estimates):
            nonlocal last_stamp
            latencies.extend(float(e.timing.get('total', math.nan)) for e in estimates)
            poses, last = outputs.add(estimates, on_nonfinite=lambda e: log(
                f'tick {e.k}: the estimate is not finite; not written'))
            for msg in poses:
                stamp = conv.time_to_ns(msg.header.stamp)
                writer.write(POSE_TOPIC, msg, stamp, stamp)
            if last is not None:
                path, markers = outputs.visualization(last)
                writer.write(PATH_TOPIC, path, last.stamp_ns, last.stamp_ns)
                writer.write(LANDMARKS_TOPIC, markers, last.stamp_ns, last.stamp_ns)
            if estimates:
                last_stamp = estimates[-1].stamp_ns

        for topic, _type, msg, _log, _pub in read_messages(
                input_path, [*MEASUREMENT_TOPICS, *truth_topics]):
            if topic in TRUTH_TOPICS:
                stamp = conv.time_to_ns(msg.header.stamp)
                writer.write(topic, msg, stamp, stamp)
                continue
            received[topic] += 1
            try:
                if topic == '/wheel_speeds':
                    stream, rec = 'wheel_speeds', conv.wheel_speeds_from_msg(msg, base)
                elif topic == '/inertial_delta':
                    stream, rec = 'inertial', conv.inertial_from_msg(
                        msg, assembler.dt_vis_ns, mapf)
                else:
                    stream, rec = 'bearings', conv.bearings_from_msg(msg, base)
            except conv.MalformedMessage as e:
                assembler.note_malformed({'/wheel_speeds': 'wheel_speeds',
                                          '/inertial_delta': 'inertial',
                                          '/bearings': 'bearings'}[topic], str(e))
                continue
            emit(getattr(assembler, 'add_' + stream)(rec))
        emit(assembler.flush())
        if last_stamp is not None:
            writer.write(DIAGNOSTICS_TOPIC, outputs.diagnostics(
                assembler, last_stamp, NODE_NAME, hardware_id=HARDWARE_ID),
                last_stamp, last_stamp)
        level, message, values = outputs.status(assembler)
        problems = dict(assembler.problems())
        if outputs.counters['estimates_nonfinite']:
            problems['estimates_nonfinite'] = outputs.counters['estimates_nonfinite']
        counts = dict(writer.message_counts)
    lat = np.array([x for x in latencies if math.isfinite(x)]) * 1e3
    return {'received': received, 'counters': values, 'problems': problems,
            'level': level, 'message': message,
            'written': counts, 'has_ground_truth': TRUTH_POSE_TOPIC in truth_topics,
            'latency_p50_ms': float(np.percentile(lat, 50)) if lat.size else math.nan,
            'latency_max_ms': float(lat.max()) if lat.size else math.nan}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog='run_bag', formatter_class=argparse.RawDescriptionHelpFormatter,
        description='Run the BCD-MHE estimator offline over the measurements of an MCAP bag '
                    'and write its outputs (/bcmhe/pose, /bcmhe/path, /bcmhe/landmarks, '
                    '/diagnostics, plus the ground truth) to another MCAP, with log_time = '
                    'publish_time = the tick stamp (simulation time). No DDS.',
        epilog='example:\n  run_bag runs/circle.mcap --params-file config/estimator.yaml '
               '-p horizon:=5\n\nexit status: 0 done, 1 unreadable input or no estimate, '
               '2 bad arguments or parameters')
    parser.add_argument('input', metavar='INPUT.mcap')
    parser.add_argument('-o', '--output', default=None, metavar='OUTPUT.mcap',
                        help='default: INPUT with .estimates.mcap')
    parser.add_argument('--params-file', default=None, metavar='YAML',
                        help='ROS 2 params file with a bcmhe_estimator: ros__parameters '
                             'section (e.g. config/estimator.yaml)')
    parser.add_argument('--profile', choices=sorted(PROFILES), default=None,
                        help='apply this settings profile on top of the params file')
    parser.add_argument('-p', '--param', action='append', default=[], metavar='NAME:=VALUE',
                        help='override one parameter, typed as ROS types it (repeatable)')
    parser.add_argument('--with-latency', action='store_true',
                        help='write the measured tick latencies into /diagnostics (they vary '
                             'from run to run; without this flag every run writes the same '
                             'messages)')
    return parser


def _print_report(result: dict, output: str):
    counters = result['counters']
    print('input: ' + ', '.join(f'{t}={n}' for t, n in result['received'].items()))
    print(f'ticks: {counters["ticks"]} (forced by the final flush or gaps: '
          f'{counters["forced_ticks"]}), estimates written: '
          f'{counters["estimates_published"]}, not finite: {counters["estimates_nonfinite"]}')
    print('input counters: ' + ', '.join(f'{k}={counters[k]}' for k in
                                         ('wheel_speeds_received', 'inertial_received',
                                          'bearings_received')))
    problems = result['problems']
    print('input problems (rejected, dropped, replaced): '
          + (', '.join(f'{k}={v}' for k, v in problems.items()) or 'none'))
    print(f'status: {result["level"]}: {result["message"]}')
    print(f'offline tick latency [ms]: p50 {result["latency_p50_ms"]:.2f}, '
          f'max {result["latency_max_ms"]:.2f} (wall time of this run)')
    print(f'wrote {sum(result["written"].values())} messages to {output}: '
          + ', '.join(f'{t}={n}' for t, n in result['written'].items()))


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = build_parser().parse_args(list(sys.argv[1:] if argv is None else argv))
    output = args.output or default_output(args.input)
    try:
        settings, node, unknown = build_settings(args.params_file, args.profile, args.param)
    except ParameterError as e:
        print(f'run_bag: {e}', file=sys.stderr)
        return 2
    if unknown:
        print(f'run_bag: ignoring unknown parameter(s): {", ".join(unknown)}', file=sys.stderr)
    if not os.path.isfile(args.input):
        print(f'run_bag: {args.input}: no such file', file=sys.stderr)
        return 1
    if os.path.abspath(output) == os.path.abspath(args.input):
        print('run_bag: the output would overwrite the input; pass another -o', file=sys.stderr)
        return 2
    try:
        result = run(args.input, output, settings, node, with_latency=args.with_latency)
    except (ValueError, LookupError, OSError) as e:
        print(f'run_bag: {e}', file=sys.stderr)
        return 1
    _print_report(result, output)
    if result['has_ground_truth']:
        print(format_summary(evaluate_bag(output)))
    if not result['written'].get(POSE_TOPIC):
        print(f'run_bag: no estimate: {args.input} has no complete tick', file=sys.stderr)
        return 1
    return 0


if __name__ == '__main__':
    sys.exit(main())
