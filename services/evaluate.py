"""`ommatidia evaluate`: the evaluator service on the mesh.

Subscribes (with wildcards: it is a service) to every camera's estimates and tracker
messages, the ground truth and the simulator's control key, collects them while the
sequence runs, and at the end scores every frame and writes the same metrics and JSON
as `ommatidia run` (the same :class:`services.evaluator.Evaluator` does the scoring).
Scoring waits for the end so that the evaluator takes no CPU from the agents while they
run.  A camera that never reports a frame counts as reporting nobody.

Classification: the classifying agents' estimates carry each tracker's
belief; the evaluator scores TC / P and the time to classify everybody on them exactly as
`ommatidia run` does (:class:`services.classification.ClassificationAccumulator`): the
drones that reported, or every camera of the static baseline.
"""

from __future__ import annotations

import bisect
import json
import threading
import time
from collections import defaultdict

import numpy as np

from camera_agent.manager import TrackEstimates
from drone_agent.viewpoints import DEFAULT_POLICY
from protocol import (ProtocolError, decode_control, decode_estimates, decode_truth,
                      estimates_origin, keys, tracker_count)
from sim_bridge.clocks import SAME_INSTANT_S, camera_clocks
from sim_bridge.publisher import EVALUATOR_ID
from sim_bridge.site import Site

from .classification import ClassificationAccumulator
from .evaluator import Evaluator
from .mesh import MeshSettings, Stop, open_session, say
from .pipeline import RunRecord

#: How long after the end message missing reports are waited for.
END_GRACE_S = 3.0
#: How long the evaluator goes on listening once every static camera has reported every
#: frame: a drone's reports of the last frames may still be on their way.  The simulator
#: paces on them, so they left before its end message, but messages from different
#: publishers may arrive in any order.
END_SETTLE_S = 0.5


def _estimates(msg) -> TrackEstimates:
    return TrackEstimates(msg.ids, msg.global_ids, msg.x, msg.P, msg.measured)


def _empty() -> TrackEstimates:
    return TrackEstimates(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 7)),
                          np.zeros((0, 7, 7)), np.zeros(0, bool))


class MeshEvaluator:
    def __init__(self, site: Site, settings: MeshSettings, progress=None,
                 policy: str = DEFAULT_POLICY):
        """``policy``: what the drones fly ("static" for the static baseline), the label
        of the JSON's classification."""
        self.site, self.settings, self.progress = site, settings, progress
        self.cameras = [c.id for c in site.cameras]
        self.drones = [d.id for d in site.drones]
        self.models = site.camera_models()
        self.evaluator = Evaluator(site, self.cameras)
        self.policy = policy
        self.classification: ClassificationAccumulator | None = None
        self.truth: dict[int, object] = {}
        self.reports: dict[int, dict[str, bytes]] = defaultdict(dict)  # undecoded
        self.cycle_ms: list[float] = []
        self.track_bytes = self.track_count = self.dropped = 0
        self.frames: int | None = None
        self.seed = 0
        self.realtime = False  # the run's control messages say (see _latest_reports)
        self.ended_at: float | None = None
        self.last_report_at = time.monotonic()
        self.complete: set[int] = set()  # frames whose truth and every report are in
        self.lock = threading.Condition()

    # -- callbacks --------------------------------------------------------------------
    def _guard(self, what: str, fn, data: bytes):
        try:
            return fn(data)
        except ProtocolError as err:
            self.dropped += 1
            say(f"evaluator: dropped a {what} message: {err}")
            return None

    def on_truth(self, data: bytes) -> None:
        msg = self._guard("truth", decode_truth, data)
        if msg is not None:
            with self.lock:
                self.truth[msg.frame] = msg
                self._check_complete(msg.frame)

    def on_estimates(self, data: bytes) -> None:
        # Only the header now: the full decode waits for the end, off the agents' CPU.
        origin = self._guard("estimates", estimates_origin, data)
        if origin is not None and (origin[0] in self.models or origin[0] in self.drones):
            with self.lock:
                self.reports[origin[1]][origin[0]] = data
                self.last_report_at = time.monotonic()
                self._check_complete(origin[1])

    def on_tracks(self, data: bytes) -> None:
        count = self._guard("tracker", tracker_count, data)
        if count is not None:
            self.track_bytes += len(data)
            self.track_count += count

    def on_control(self, data: bytes) -> None:
        msg = self._guard("control", decode_control, data)
        if msg is None:
            return
        with self.lock:
            self.frames, self.seed, self.realtime = msg.frames, msg.seed, msg.realtime
            if msg.event == "end":
                self.ended_at = time.monotonic()
            self.lock.notify_all()

    def take(self, key: str, data: bytes) -> None:
        """One message by the key it came on (a recorded log's replay); kinds the
        evaluator does not score are ignored."""
        handler = {"truth": self.on_truth, "estimates": self.on_estimates,
                   "tracks": self.on_tracks, "control": self.on_control}.get(keys.kind_of(key))
        if handler is not None:
            handler(data)

    def status(self) -> dict:
        return {"id": EVALUATOR_ID, "role": "evaluator", "site": self.site.name,
                "frame": max(self.truth, default=-1), "cycle_ms": 0.0, "neighbours": [],
                "dropped": self.dropped}

    # -- collecting, then scoring -------------------------------------------------------
    def _check_complete(self, frame: int) -> None:
        """Mark ``frame`` complete once its truth and every camera's report are in.
        Checked per message rather than by scanning every frame (which grew with the
        run): the evaluator shares the CPU with the agents while the sequence runs."""
        if (frame not in self.complete and frame in self.truth
                and set(self.cameras) <= self.reports.get(frame, {}).keys()):
            self.complete.add(frame)
            self.lock.notify_all()

    def _finished(self) -> bool:
        """The sequence has ended and every report is in, or the grace time is over."""
        if self.ended_at is None or self.frames is None:
            return False
        return (len(self.complete) >= self.frames
                or time.monotonic() - self.ended_at > END_GRACE_S)

    def _settled(self) -> bool:
        """No report for ``END_SETTLE_S`` since the end message or the last report."""
        return (self.ended_at is not None
                and time.monotonic() - max(self.ended_at, self.last_report_at) > END_SETTLE_S)

    def _report(self, data: bytes | None) -> tuple[TrackEstimates, np.ndarray]:
        """A report's estimates and beliefs (n, G) ((0, 0) for a missing report)."""
        msg = self._guard("estimates", decode_estimates, data) if data is not None else None
        if msg is None:
            return _empty(), np.zeros((0, 0))
        self.cycle_ms.append(msg.cycle_ms)
        return _estimates(msg), msg.beliefs

    def _classifiers(self) -> list[str]:
        """Who classified: every camera of the static baseline, else the drones that
        reported a frame."""
        if self.policy == "static":
            return self.cameras
        return [d for d in self.drones if any(d in r for r in self.reports.values())]

    def _score(self) -> None:
        classifiers = self._classifiers()
        classes = self.site.classifier_params().classes
        if classifiers:
            self.classification = ClassificationAccumulator(classifiers)
        latest = self._latest_reports() if self.realtime else None
        for k in sorted(self.truth):
            reports = self.reports.get(k, {})
            decoded = ({c: self._report(reports.get(c)) for c in self.cameras} if latest is None
                       else {c: latest(c, self.truth[k].time) for c in self.cameras})
            # Drones that flew this frame join the network's ground-plane tracks, as in
            # `ommatidia run --drones` (the image plane is the static cameras').
            decoded.update({d: self._report(reports[d]) for d in self.drones if d in reports})
            est = {c: e for c, (e, _) in decoded.items()}
            self.evaluator.add(k, self.truth[k], self.models, est)
            if self.classification is None:
                continue
            views = {}
            for c in classifiers:
                e, beliefs = decoded.get(c, (_empty(), np.zeros((0, 0))))
                if beliefs.shape != (len(e.ids), classes):  # missing, or not classifying
                    e, beliefs = _empty(), np.zeros((0, classes))
                views[c] = (e.x[:, :2], beliefs)
            truth = self.truth[k]
            self.classification.add(truth.time, truth.positions[:, :2], truth.classes, views)

    def _latest_reports(self):
        """Real time (docs/time.md): each camera's frames are its own captures, numbered
        and timed by it, not the pedestrians' frames.  Returns a function giving camera
        ``c``'s report at true time T as ``ommatidia run --realtime`` scores it: its
        latest estimates captured by then, by its own clock, predicted to that instant
        with its trackers' motion model (none before its first report)."""
        clocks, config = camera_clocks(self.site), self.site.tracker_config()
        timeline: dict[str, tuple[list[float], list]] = {}
        for c in self.cameras:
            msgs = [m for m in (self._guard("estimates", decode_estimates, r[c])
                                for _, r in sorted(self.reports.items()) if c in r)
                    if m is not None]
            msgs.sort(key=lambda m: m.stamp)
            timeline[c] = ([m.stamp for m in msgs], msgs)
            self.cycle_ms.extend(m.cycle_ms for m in msgs)

        def latest(c: str, true_time: float) -> tuple[TrackEstimates, np.ndarray]:
            stamps, msgs = timeline[c]
            now = clocks[c].read(true_time)
            i = bisect.bisect_right(stamps, now + SAME_INSTANT_S) - 1
            if i < 0:
                return _empty(), np.zeros((0, 0))
            return _estimates(msgs[i]).predicted(now - msgs[i].stamp, config), msgs[i].beliefs
        return latest

    def run(self, stop: Stop | None = None, idle_timeout_s: float | None = None) -> RunRecord:
        stop = stop or Stop()
        name = self.site.name
        session = open_session(self.settings)
        declared = []
        wall = time.perf_counter()
        try:
            declared += [
                session.declare_subscriber(key, lambda s, take=take: take(s.payload.to_bytes()))
                for key, take in ((keys.truth(name), self.on_truth),
                                  (keys.all_estimates(name), self.on_estimates),
                                  (keys.all_tracks(name), self.on_tracks),
                                  (keys.control(name), self.on_control))]
            declared += [
                session.declare_queryable(
                    keys.agent(name, EVALUATOR_ID),
                    lambda q: q.reply(keys.agent(name, EVALUATOR_ID),
                                      json.dumps(self.status()).encode())),
            ]
            declared.append(session.liveliness().declare_token(keys.agent(name, EVALUATOR_ID)))
            last_change, seen = time.monotonic(), -1
            with self.lock:
                while not stop and not (self._finished() and self._settled()):
                    self.lock.wait(0.2)
                    done = len(self.complete)
                    if done != seen:
                        last_change, seen = time.monotonic(), done
                        if self.progress and self.frames:
                            self.progress(min(done, self.frames), self.frames)
                    elif idle_timeout_s and time.monotonic() - last_change > idle_timeout_s:
                        say(f"evaluator: nothing new for {idle_timeout_s:.0f} s; scoring "
                            f"the {len(self.truth)} frames received")
                        break
        finally:
            for entity in reversed(declared):
                entity.undeclare()
            session.close()
        return self.scored(time.perf_counter() - wall)

    def scored(self, seconds: float) -> RunRecord:
        """Score everything collected; the record is marked interrupted unless the
        sequence ended and every report came in."""
        finished = self._finished()
        self._score()
        return self.record(seconds, interrupted=not finished)

    def record(self, seconds: float, interrupted: bool) -> RunRecord:
        ev = self.evaluator
        cycle = float(np.mean(self.cycle_ms)) if self.cycle_ms else 0.0
        rec = RunRecord(self.site, "collaborative", self.seed, ev.frames, ev.metrics(),
                        {"total": 1e3 * seconds, "per_frame": 1e3 * seconds / max(ev.frames, 1),
                         "camera_cycle": cycle},
                        {"bytes_per_tracker": self.track_bytes / max(self.track_count, 1)},
                        ev.camera_boxes, ev.truth_boxes, ev.network_rows, ev.truth_rows,
                        interrupted=interrupted)
        if self.classification is not None:
            rec.classification = self.classification.score() | {"policy": self.policy}
        reported = {d: sum(d in r for r in self.reports.values()) for d in self.drones}
        if any(reported.values()):
            # the drones' own flight figures stay with their agents; here, how many
            # frames each one's tracks joined the network's
            rec.drones = {"frames_reported": reported}
        return rec
