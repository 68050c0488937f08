"""Frames missing from a camera stream, counted from the images' header stamps (no ROS
imports: the node feeds it, the tests run it without rclpy).

What the node can count by itself (its own queue's drops, images the rmw reports lost) is not
everything a stream can lose: a reader of depth ``queue_size`` whose callbacks fall behind has
the oldest unread image replaced by DDS without any event, a driver skips frames under load,
a network link drops them. All of these show in the stamps only: the gap between two
consecutive images is then a multiple of the camera's period. ``StampGaps`` keeps the median
of the recent stamp intervals as the period and counts, for an interval of more than 1.5
periods, ``round(interval / period) - 1`` frames as missing once the next image comes no
earlier than half a period after it (a late image that the stream then catches up on, by an
early one or a burst, lost nothing; so a gap is counted one image late). Every interval
enters the median, gaps too, so a camera that changes its rate for good is followed within
half the window instead of being counted as losing frames forever; stamps of 0 (a driver that
does not set
them) and stamps that go backwards are not intervals (the latter are counted apart, and the
next interval is measured from the image after them).
"""

from __future__ import annotations

import collections
import math
import statistics

#: An interval counts as a gap above this many periods (a camera's own jitter stays well
#: under half a period) ...
GAP_FACTOR = 1.5
#: ... unless the next one is shorter than this many: then the image was late, not the ones
#: before it lost (a publisher that was held up and catches up on its schedule, or sends
#: what it queued in a burst)
EARLY_FACTOR = 0.5


class StampGaps:
    """``update(stamp)`` per received image (seconds); ``missing`` frames in all, over
    ``gaps`` gaps; ``backwards`` stamps earlier than the previous one."""

    def __init__(self, window: int = 50, min_intervals: int = 5) -> None:
        if window < 1 or min_intervals < 1:
            raise ValueError(f'StampGaps: window and min_intervals must be >= 1, got '
                             f'{window}, {min_intervals}')
        self.min_intervals = int(min_intervals)
        self._intervals: collections.deque = collections.deque(maxlen=int(window))
        self.reset()

    def reset(self) -> None:
        self._intervals.clear()
        self._last = None
        self._pending = 0  # frames a long interval would make missing, until the next one
        self.missing = 0
        self.gaps = 0
        self.backwards = 0

    @property
    def period(self) -> float:
        """The median recent interval (seconds); NaN before ``min_intervals`` of them."""
        if len(self._intervals) < self.min_intervals:
            return float('nan')
        # statistics' median of the deque: the same value, without an array per image
        # (this runs in the subscription callback, under the node's queue lock)
        return float(statistics.median(self._intervals))

    def update(self, stamp: float) -> int:
        """Note one image's stamp; returns how many frames this image confirms as missing
        (those of the gap before the previous image)."""
        if not stamp > 0.0 or not math.isfinite(stamp):
            return 0
        last, self._last = self._last, stamp
        if last is None:
            return 0
        dt = stamp - last
        if dt < 0.0:  # out of order, or the clock was reset (a bag replayed again):
            self.backwards += 1  # measure again from the next image on
            self._last, self._pending = None, 0
            return 0
        period = self.period
        committed = 0
        if self._pending:  # the previous interval was long: lost frames, or a late one?
            if not dt >= EARLY_FACTOR * period:  # early (or a burst): it caught up, late
                self._pending = 0
            else:
                committed, self._pending = self._pending, 0
                self.missing += committed
                self.gaps += 1
        if dt > 0.0:
            self._intervals.append(dt)
            if period > 0.0 and dt > GAP_FACTOR * period:
                self._pending = max(1, int(round(dt / period)) - 1)
        return committed
