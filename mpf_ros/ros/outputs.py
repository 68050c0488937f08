"""The node's outputs besides /mpf/match, built from a match and the map: the pose for
/mpf/pose (and initialpose_topic) with its covariance, and the debug image. Message
construction only; the node publishes them."""

from __future__ import annotations

import math

import numpy as np
from geometry_msgs.msg import PoseWithCovarianceStamped
from sensor_msgs.msg import Image

from mpf_ros.core.describe.debug_view import compose, decode_thumbnail
from mpf_ros.core.errors import MPFError
from mpf_ros.core.map import poses as pose_model


def pose_outputs(store, values) -> tuple[dict | None, str]:
    """``(model, log line)``: per-template spacing and heading spread for /mpf/pose, or None
    when the map has no x, y positions (then /mpf/pose is off, and the line, '' when
    publish_pose is off anyway, says why; an
    explicit initialpose_topic on such a map raises ``MPFError``, failing configure)."""
    if not store.has_poses:
        what = {'latlon': 'lat/lon positions (published on /mpf/fix instead)'}.get(
            store.position_kind, 'no positions')
        if values['initialpose_topic']:
            raise MPFError(f'initialpose_topic {values["initialpose_topic"]!r} needs a map '
                           'with x, y poses (build-map --pose-topic, or --metadata with '
                           f'x,y); {values["map_path"]} has {what}')
        line = f'/mpf/pose is not published: the map has {what}; expected x, y poses ' \
            '(build-map --pose-topic TOPIC)' if values['publish_pose'] else ''
        return None, line
    n = store.n_templates
    spacing = pose_model.template_spacing(store.positions, 'xy')
    spread = np.full(n, np.nan) if store.yaw is None else pose_model.heading_spread(store.yaw)
    recorded = store.frame_ids[0] if store.frame_ids else 'unknown'
    line = (f'poses: {n} templates, median spacing {np.nanmedian(spacing):.2f} m, heading '
            f'{"yes" if store.yaw is not None else "no (yaw variance 1e6)"}, recorded in frame '
            f'{recorded!r}, published in map_frame {values["map_frame"]!r}')
    return {'spacing': spacing, 'yaw_spread': spread}, line


def pose_message(store, model: dict, result, stamp, frame_id: str,
                 radius: int) -> PoseWithCovarianceStamped | None:
    """The matched template's pose with a covariance from the match's interval of templates
    (``poses.interval_covariance``: its 95 % bound along the route is the interval), or from
    the map's spacing and the confidence where there is no interval
    (``poses.pose_covariance``); None where the template has no position."""
    i = result.template
    x, y = store.positions[i]
    if not np.isfinite([x, y]).all():
        return None
    p = PoseWithCovarianceStamped()
    p.header.stamp = stamp
    p.header.frame_id = frame_id
    p.pose.pose.position.x, p.pose.pose.position.y = float(x), float(y)
    yaw = float(store.yaw[i]) if store.yaw is not None else float('nan')
    if math.isfinite(yaw):
        p.pose.pose.orientation.z = math.sin(yaw / 2.0)
        p.pose.pose.orientation.w = math.cos(yaw / 2.0)
    else:
        p.pose.pose.orientation.w = 1.0
    spread = float(model['yaw_spread'][i]) if math.isfinite(yaw) else float('nan')
    if result.interval_low >= 0:  # along the route: the interval of the posterior
        cov = pose_model.interval_covariance(store.positions, i, result.interval_low,
                                             result.interval_high, float(model['spacing'][i]),
                                             float(result.confidence), radius, spread)
    else:  # no posterior (SeqSLAM): the map's spacing over the confidence
        cov = pose_model.pose_covariance(float(model['spacing'][i]),
                                         float(result.confidence), radius, spread)
    p.pose.covariance = [float(v) for v in cov.ravel()]
    return p


def debug_image(store, header, rgb: np.ndarray, result) -> Image:
    """The frame beside the matched template's thumbnail, with the verdict written on it
    (rgb8)."""
    if result.localized:
        thumb = decode_thumbnail(store.thumbnail_bytes(result.template))
        lines = [f'frame {result.frame}  ->  template {result.template} '
                 f'({store.names[result.template]})',
                 f'quality {result.quality:.3f}  confidence {result.confidence:.3f}  '
                 f'speed {result.speed:.2f}  '
                 + (f'revised {result.revision_rate:.0%}  '
                    if math.isfinite(result.revision_rate) else '')
                 + f'{"ACCEPTED" if result.accepted else "not accepted"}']
        accepted = bool(result.accepted)
    else:
        thumb, accepted = None, None
        lines = [f'frame {result.frame}: not localized yet (sequence of '
                 f'{result.sequence_length} frames)']
    img = compose(rgb, thumb, lines, accepted)
    out = Image()
    out.header = header
    out.height, out.width = int(img.shape[0]), int(img.shape[1])
    out.encoding, out.is_bigendian, out.step = 'rgb8', 0, int(img.shape[1] * 3)
    out.data = img.tobytes()
    return out
