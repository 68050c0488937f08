"""The decision of one frame: what is published, how sure it is, and whether to act on it,
from the evidence an engine produced (its match and its posterior over the map) and what
geometric verification said of it.

A match is ``accepted`` when the engine's posterior puts at least ``accept_confidence`` of
the robot within ``confidence_radius`` templates of it (the engine decides that itself, with
its gates), or when geometric verification confirms the path and places it within the ground
truth's tolerance (``verify.PEAK_RADIUS`` templates) of where the engine put it: the geometry
confirms the place, and the engine and the geometry agree on the position along the route.
A verified path whose best shift lies further away is a disagreement about where along the
route the robot is (neighbouring templates share most of their view, and their inliers can
peak a few templates off), and nothing is accepted; the match is still reported where the
geometry puts it, which is right more often than where the engine put it. The published
``confidence`` is always that of the published template: for a verified match, the posterior's mass around it once
the robot is known to be on the verified stretch (the shifts the verifier compared).

ROS-free; numpy only.
"""

from __future__ import annotations

import dataclasses
import math

from mpf_ros.core.config import EngineConfig
from mpf_ros.core.decide.posterior import INTERVAL_LEVEL, INTERVAL_TEMPERATURE, Belief
from mpf_ros.core.decide.verify import PEAK_RADIUS, SHIFT, Verdict
from mpf_ros.core.sequence.engine import MatchResult


def decide(result: MatchResult, belief: Belief | None, verdict: Verdict | None,
           config: EngineConfig, n_templates: int,
           interval_temperature: float = INTERVAL_TEMPERATURE,
           frame_evidence=None) -> MatchResult:
    """The published result of a frame from the engine's ``result``, its ``belief`` (None
    where the engine has none: SeqSLAM) and verification's ``verdict`` (None: not verified
    this frame). A verified match the engine did not accept itself is moved to the verified
    shift, and accepted when that shift is within ``PEAK_RADIUS`` templates (not accepted,
    and not ``verified``, beyond). Every localized result gets the interval of
    templates that holds ``INTERVAL_LEVEL`` of the posterior, read at ``interval_temperature``
    times the confidence's temperature (within the verified stretch, for a verified match),
    around the published template. ``frame_evidence(template)``: the newest frame's own
    emission at a template (``MPFEngine.frame_evidence``); with an off-route level, a match
    whose frame scores below it is not accepted."""
    if not result.localized:
        return result
    changes: dict = {}
    template, path = result.template, result.path
    if verdict is not None:
        changes['verify_ratio'] = verdict.ratio if math.isfinite(verdict.decoy) \
            else float('nan')
        if verdict.verified and result.accepted:  # the engine's acceptance stands where it is
            changes['verified'] = True
        elif verdict.verified:
            # reported where the geometry puts it (it is right more often than the engine
            # there), accepted only where the two agree within the tolerance
            n = int(n_templates)
            s = verdict.shift
            # ... and never off the route: the geometry confirms the stretch the path held,
            # which lags a robot that has just left it
            agree = abs(s) <= PEAK_RADIUS and not result.off_route
            template = int(min(max(result.template + s, 0), n - 1))
            path = tuple(int(min(max(k + s, 0), n - 1)) for k in result.path)
            changes.update(template=template, path=path, accepted=agree, verified=agree)
            if belief is not None:
                belief = belief.within(result.template - SHIFT, result.template + SHIFT)
                changes['confidence'] = belief.mass(template, config.confidence_radius)
    if belief is not None:
        lo, hi = belief.tempered(interval_temperature).interval(template, INTERVAL_LEVEL)
        changes.update(interval_low=lo, interval_high=hi)
    level = config.off_route_level
    if level is not None and frame_evidence is not None and \
            changes.get('accepted', result.accepted):
        # the newest frame itself must match the published place at least as well as the
        # off-route state explains it: a robot that has just left the route is still on it
        # by the sequence's memory for a frame or two, never by that frame
        if not frame_evidence(template) >= level:
            changes['accepted'] = False
    return dataclasses.replace(result, **changes) if changes else result

