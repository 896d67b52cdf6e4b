"""``run_bag``: run the estimator over the measurements of an MCAP bag, offline, without DDS.

    python -m bcmhe_ros.bag.run_bag INPUT.mcap [-o OUTPUT.mcap] [--params-file config/estimator.yaml]
            [--profile anchored|anchored_inertial|paper|consistent] [-p name:=value ...]

Reads ``/wheel_speeds``, ``/inertial_delta`` and ``/bearings`` (``mcap_io.read_messages``, in
log-time order; a truncated bag is read up to its last complete chunk), feeds them through
``ros.measurement_input`` exactly as ``estimator_node`` does (conversion, ``TickAssembler``), at the end of
the data, ``flush()``es it (the live node does that after ``stall_timeout``). Every estimate's
messages come from ``ros.estimate_messages.EstimateOutputs``, the code the live node publishes
with, so for the same input the messages are byte-identical to the node's: ``/bcmhe/pose``
per tick; ``/bcmhe/path`` and ``/bcmhe/landmarks`` after every input that produced ticks
(the node with ``visualization_period`` 0.0). With ``visualization_period`` T > 0 they are
drawn at most every T s of *stamp* time (the live node counts wall time) and always for the
last estimate: the path is republished whole, so on a 15-min run (8,800 ticks) drawing every
tick writes ~1 GB and takes most of the run's time (MRCLAM: ``config/mrclam.yaml`` sets 1.0).
At the end one ``/diagnostics`` status (``bcmhe_estimator: inputs and ticks``, hardware_id
``run_bag``) with the counters.

OUTPUT (default: INPUT with ``.estimates.mcap``) holds those four topics with the types and
offered QoS of the live node (``ros.topics.ESTIMATOR_OUTPUTS``), a copy of
``/ground_truth/pose`` and ``/ground_truth/landmarks`` when the input has them, so it can be
scored on its own (``bag.evaluate``), and ``/tf`` (``tf2_msgs/msg/TFMessage``, ``bag.tf_bag``):
map -> base_link per estimate, map -> base_link_truth per truth pose. ``--tum-out DIR`` also
writes ``DIR/estimate.tum`` and ``DIR/ground_truth.tum`` (``bag.tum``, for ``evo_ape tum``).
Times: **log_time = publish_time = the header stamp
(simulation time)** for every message of OUTPUT, estimates and truth alike: an offline run has
no meaningful wall time, and sim time makes OUTPUT comparable with any recording by stamp.

Deterministic: the same INPUT and settings give the same OUTPUT, message for message (no wall
time anywhere: chunks close by size only, and the tick latencies in ``/diagnostics`` are
written as ``nan`` unless ``--with-latency``; they are printed either way). Not always byte for
byte: rclpy's CDR serializer leaves alignment padding uninitialised (e.g. in ``nav_msgs/Path``
after each pose's ``frame_id``), so only those padding bytes may differ between runs.

Settings: the EstimatorSettings fields of ``bcmhe_estimator: ros__parameters`` in
``--params-file`` (default: none, i.e. the EstimatorSettings defaults), then the changes of
``--profile``, then the settings the bag itself records (the JSON ``settings`` of its MCAP
metadata record ``bcmhe_ros.recording``: facts of the recording such as the robot, the clocks
and the known initial pose, written by ``bag.import_mrclam``; printed), then ``-p`` overrides.
A bag without ``/inertial_delta`` (a robot with no inertial source) runs the anchored MHE with
``motion_links: wheels``, the wheel-odometry link alone (logged); ``bcd`` then gets the
odometry-predicted increment for every tick (``inertial_missing``). Values are typed as ROS types them (YAML; ``1`` is an
integer, ``1.0`` a float, ``[0.001, 0.001]`` a float list) and must have the parameter's type,
as for the node, and are checked by the node's own schema (``ros.parameters``). The node
parameters ``map_frame``, ``base_frame``, ``path_max_length`` and ``ellipse_sigma`` shape the
messages and are applied; the other node parameters concern live timing and are checked, then
ignored; unknown names are reported and ignored. A bad value exits with status 2 and a message
naming the parameter.

Exit status: 0 = done; 1 = no estimate; 2 = bad arguments or parameters, or an unusable
INPUT or OUTPUT path (no such file, a directory, not an MCAP file, not writable: one line
naming it); 3 = INPUT is damaged (every chunk's CRC is checked; each damaged chunk is skipped
with one line naming its byte offset and the messages lost, the rest is processed).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
from typing import Optional, Sequence

import numpy as np

from ..core.settings import PROFILES, EstimatorSettings
from ..core.tick_assembler import TickAssembler
from ..ros import conversions as conv
from ..ros import topics
from ..ros.estimate_messages import EstimateOutputs
from ..ros.measurement_input import MeasurementInput
from ..ros.parameters import ParameterError, build_settings, ros_literal
from .evaluate import evaluate_bag, format_summary
from .mcap_io import (BagError, McapWriter, check_input_bag, check_output_path, read_messages,
                      read_metadata, topics_and_types)
from .tf_bag import TF_TYPE, tf_definition, tf_from_pose_msg
from .tum import write_tum

HARDWARE_ID = 'run_bag'
RECORDING_METADATA = 'bcmhe_ros.recording'
"""Name of the MCAP metadata record in which a bag's producer describes the recording; its
``settings`` key is a JSON object of EstimatorSettings values (module doc)."""


def recorded_settings(path: str) -> dict:
    """The EstimatorSettings values a bag records about itself ({} when it records none)."""
    meta = read_metadata(path).get(RECORDING_METADATA, {})
    if 'settings' not in meta:
        return {}
    values = json.loads(meta['settings'])
    if not isinstance(values, dict):
        raise ValueError(f'{path}: metadata {RECORDING_METADATA} settings is not a JSON object')
    return values


# --- the run ------------------------------------------------------------------------------
def default_output(path: str) -> str:
    base = path[:-len('.mcap')] if path.endswith('.mcap') else path
    return base + '.estimates.mcap'


def _settings_json(settings: EstimatorSettings) -> str:
    return json.dumps({k: list(v) if isinstance(v, tuple) else v
                       for k, v in dataclasses.asdict(settings).items()}, sort_keys=True)


def run(input_path: str, output_path: str, settings: EstimatorSettings, node: dict,
        with_latency: bool = False, log=None) -> dict:
    """Process ``input_path`` into ``output_path``; returns counts and counters (``damage``:
    one line per damaged chunk or message of the input that was skipped)."""
    log = log or (lambda line: print(f'run_bag: {line}', file=sys.stderr))
    damage: list = []

    def on_damage(line: str):
        damage.append(line)
        log(line)

    available = topics_and_types(input_path)
    for t in topics.MEASUREMENTS:
        if t.name in available and available[t.name] != t.type:
            raise ValueError(f'{input_path}: {t.name} has type {available[t.name]}, expected '
                             f'{t.type}')
    truth = [t for t in topics.GROUND_TRUTH if available.get(t.name) == t.type]
    if (topics.INERTIAL_DELTA.name not in available and settings.method == 'anchored'
            and settings.motion_links != 'wheels'):
        log(f'no {topics.INERTIAL_DELTA.name} in the bag: motion_links wheels (the '
            f'wheel-odometry link) instead of {settings.motion_links}')
        settings = settings.replace(motion_links='wheels')
    outputs = EstimateOutputs(node['map_frame'], node['path_max_length'],
                              node['ellipse_sigma'], record_latency=with_latency)
    pose_topic, path_topic, landmarks_topic, diagnostics_topic = \
        topics.names(topics.ESTIMATOR_OUTPUTS)
    received = {t: 0 for t in topics.names(topics.MEASUREMENTS)}
    latencies = []
    last_stamp = None

    with TickAssembler(settings, log=log) as assembler, \
            McapWriter(output_path, flush_interval_s=None) as writer:
        feed = MeasurementInput(assembler, node['base_frame'], node['map_frame'])
        writer.add_metadata('bcmhe_ros', {'producer': 'bcmhe_ros.bag.run_bag',
                                          'input': os.path.basename(input_path),
                                          'settings': _settings_json(settings)})
        for t in (*topics.ESTIMATOR_OUTPUTS, *truth):
            writer.add_topic(t.name, t.type, t.qos)
        writer.add_topic(topics.TF.name, TF_TYPE, topics.TF.qos, definition=tf_definition())

        def write_tf(topic, msg, log_time):
            stamp, data = tf_from_pose_msg(topic, msg)
            writer.write(topics.TF.name, data, log_time, log_time)

        period_ns = int(round(node['visualization_period'] * 1e9))
        drawn = {'at': None, 'pending': None}

        def draw(est):
            path, markers = outputs.visualization(est)
            writer.write(path_topic, path, est.stamp_ns, est.stamp_ns)
            writer.write(landmarks_topic, markers, est.stamp_ns, est.stamp_ns)
            drawn.update(at=est.stamp_ns, pending=None)

        def emit(estimates):
            nonlocal last_stamp
            latencies.extend(float(e.timing.get('total', math.nan)) for e in estimates)
            poses, last = outputs.add(estimates, on_nonfinite=lambda e: log(
                f'tick {e.k}: the estimate is not finite; not written'))
            for msg in poses:
                stamp = conv.time_to_ns(msg.header.stamp)
                writer.write(pose_topic, msg, stamp, stamp)
                write_tf(pose_topic, msg, stamp)
            if last is not None:
                if period_ns and drawn['at'] is not None and \
                        last.stamp_ns - drawn['at'] < period_ns:
                    drawn['pending'] = last        # drawn later, or at the end of the data
                else:
                    draw(last)
            if estimates:
                last_stamp = estimates[-1].stamp_ns

        for topic, _type, msg, _log, _pub in read_messages(
                input_path, [*received, *topics.names(truth)], damage=on_damage, truncated=log):
            if topic not in received:              # ground truth: copied, stamped by header
                stamp = conv.time_to_ns(msg.header.stamp)
                writer.write(topic, msg, stamp, stamp)
                if topic == topics.GROUND_TRUTH_POSE.name:
                    write_tf(topic, msg, stamp)
                continue
            received[topic] += 1
            emit(feed.add_topic(topic, msg))
        emit(assembler.flush())
        if drawn['pending'] is not None:           # the final map and path, always
            draw(drawn['pending'])
        if last_stamp is not None:
            writer.write(diagnostics_topic, outputs.diagnostics(
                assembler, last_stamp, topics.ESTIMATOR_NODE, hardware_id=HARDWARE_ID),
                last_stamp, last_stamp)
        level, message, values = outputs.status(assembler)
        problems = dict(assembler.problems())
        if outputs.counters['estimates_nonfinite']:
            problems['estimates_nonfinite'] = outputs.counters['estimates_nonfinite']
        counts = dict(writer.message_counts)
    lat = np.array([x for x in latencies if math.isfinite(x)]) * 1e3
    return {'received': received, 'counters': values, 'problems': problems, 'damage': damage,
            'motion_links': settings.motion_links,
            'level': level, 'message': message,
            'written': counts, 'has_ground_truth': topics.GROUND_TRUTH_POSE in truth,
            'latency_p50_ms': float(np.percentile(lat, 50)) if lat.size else math.nan,
            'latency_p99_ms': float(np.percentile(lat, 99)) if lat.size else math.nan,
            'latency_max_ms': float(lat.max()) if lat.size else math.nan}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog='run_bag', formatter_class=argparse.RawDescriptionHelpFormatter,
        description='Run the BCD-MHE estimator offline over the measurements of an MCAP bag '
                    'and write its outputs (/bcmhe/pose, /bcmhe/path, /bcmhe/landmarks, '
                    '/diagnostics, plus the ground truth) to another MCAP, with log_time = '
                    'publish_time = the tick stamp (simulation time). No DDS.',
        epilog='example:\n  run_bag runs/circle.mcap --params-file config/estimator.yaml '
               '-p horizon:=5\n\nexit status: 0 done, 1 no estimate, 2 bad arguments, '
               'parameters or paths, 3 damaged input (the rest processed)')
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
    parser.add_argument('--tum-out', default=None, metavar='DIR',
                        help='also write DIR/estimate.tum and DIR/ground_truth.tum (TUM '
                             'format: t x y z qx qy qz qw, for evo_ape tum)')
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
        check_input_bag(args.input)
        check_output_path(output)
    except BagError as e:
        print(f'run_bag: {e}', file=sys.stderr)
        return 2
    try:
        recorded = recorded_settings(args.input)
    except (ValueError, OSError) as e:
        print(f'run_bag: {e}', file=sys.stderr)
        return 1
    if recorded:
        print('run_bag: settings recorded in the bag: '
              + ', '.join(f'{k}={v}' for k, v in recorded.items()), file=sys.stderr)
    try:
        settings, node, unknown = build_settings(
            args.params_file, args.profile,
            [*(f'{k}:={ros_literal(v)}' for k, v in recorded.items()), *args.param])
    except ParameterError as e:
        print(f'run_bag: {e}', file=sys.stderr)
        return 2
    if unknown:
        print(f'run_bag: ignoring unknown parameter(s): {", ".join(unknown)}', file=sys.stderr)
    if os.path.abspath(output) == os.path.abspath(args.input):
        print('run_bag: the output would overwrite the input; pass another -o', file=sys.stderr)
        return 2
    try:
        result = run(args.input, output, settings, node, with_latency=args.with_latency)
    except (ValueError, LookupError, OSError) as e:
        print(f'run_bag: {e}', file=sys.stderr)
        return 1
    _print_report(result, output)
    if args.tum_out:
        for path in write_tum(output, args.tum_out).values():
            print(f'wrote {path}')
    if result['has_ground_truth']:
        print(format_summary(evaluate_bag(output)))
    if not result['written'].get(topics.ESTIMATE_POSE.name):
        print(f'run_bag: no estimate: {args.input} has no complete tick', file=sys.stderr)
        return 1
    if result['damage']:
        print(f'run_bag: {args.input} is damaged: {len(result["damage"])} chunk(s) or '
              f'message(s) skipped (listed above); the rest was processed', file=sys.stderr)
        return EXIT_DAMAGED
    return 0


EXIT_DAMAGED = 3
"""Exit status when the input had damaged chunks: the rest was processed and written."""


if __name__ == '__main__':
    sys.exit(main())
