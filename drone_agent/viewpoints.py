"""Viewpoints for drones before there is a learned policy: hover over the scene centre.

The simple rule is to hover over the scene centre.  Read literally, two drones would
meet at one point, so the rule spreads them: drone i of
n hovers on the scene's long axis through the centre, ``spacing_m`` apart from the next,
at its flight height (its start height), and looks outward along that axis, the first
half one way and the second half the other.  With the default 45-degree camera that
puts the whole length of a street like ours in some drone's view, back to back.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from drone_agent.beliefs import CLASSIFIED_THRESHOLD
from drone_agent.decision import STEP_S
from drone_agent.greedy import GREEDY_STANDOFF_M, greedy_viewpoints
from sim_bridge.site import Site

#: Distance between neighbouring drones on the axis: well over any position error.
DEFAULT_SPACING_M = 6.0


def centre_viewpoints(site: Site, drone_ids: list[str], spacing_m: float = DEFAULT_SPACING_M
                      ) -> dict[str, np.ndarray]:
    """The hover viewpoint (x, y, z, yaw_deg) in the site frame of each drone."""
    b = site.bounds
    centre = np.array([(b.x_min + b.x_max) / 2, (b.y_min + b.y_max) / 2])
    along_x = (b.x_max - b.x_min) >= (b.y_max - b.y_min)
    axis = np.array([1.0, 0.0]) if along_x else np.array([0.0, 1.0])
    heading = 0.0 if along_x else 90.0
    height = {d.id: d.start[2] for d in site.drones}
    n = len(drone_ids)
    out = {}
    for i, drone in enumerate(drone_ids):
        offset = (i - (n - 1) / 2) * spacing_m
        xy = centre + offset * axis
        # Look away from the centre (a middle drone, at offset 0, looks forward).
        yaw = heading + (180.0 if offset < 0 else 0.0)
        out[drone] = np.array([xy[0], xy[1], height[drone], yaw])
    return out


class PolicyError(ValueError):
    """A viewpoint policy that cannot fly: an unknown name, missing or unreadable weights."""


#: How a drone chooses where to look: the centre-hover rule, the greedy
#: baseline, or the learned policy of eq. (11)-(12).
POLICIES = ("hover", "greedy", "learned")
#: What drones fly unless told otherwise: the learned policy with the shipped weights,
#: which beats the greedy baseline on street-busy (README).
DEFAULT_POLICY = "learned"

#: The greedy drone circles a standing person at the training environment's pace (the related work:
#: 2 m/s), so that one decision period's step round the circle is what it was trained
#: and measured with.
ORBIT_SPEED_M_S = 2.0


def check_policy(policy: str, weights=None) -> None:
    """What can be checked of a policy without loading it: the name, and that a weights
    file given exists (a drone checks this on the ground, then loads the network while
    it takes off)."""
    if policy not in POLICIES:
        raise PolicyError(f"policy must be one of {', '.join(POLICIES)}, got {policy!r}")
    if weights is not None and not Path(weights).is_file():
        raise PolicyError(f"policy weights {weights}: no such file")


class ViewpointChooser:
    """One drone's viewpoint decisions every tau_h from what it knows: the drones' poses,
    its tracker's estimates and the shared beliefs (section 5.2).  No I/O: the in-process
    fleet and the drone agent on the mesh call the same :meth:`choose`.

    ``policy``: one of :data:`POLICIES`; "learned" loads ``weights`` (a state_dict from
    `ommatidia train-policy`), by default the package's own
    (:data:`drone_agent.policy.DEFAULT_WEIGHTS`).  Every drone of a team computes the
    greedy claims of all drones, in drone-id order, from the same beliefs, and flies its
    own row; the learned policy's viewpoint (up to 10 m away, the same reading as in
    training) goes to the MPC as greedy's does."""

    def __init__(self, site: Site, drone_id: str, team: list[str],
                 policy: str = DEFAULT_POLICY,
                 weights=None):
        check_policy(policy, weights)
        if drone_id not in team:
            raise ValueError(f"{drone_id!r} is not one of the team {team}")
        self.drone_id, self.team, self.policy = drone_id, sorted(team), policy
        self.height = {d.id: d.start[2] for d in site.drones}[drone_id]
        self.hover = centre_viewpoints(site, sorted(team))[drone_id]
        self.actor = None
        if policy == "learned":
            # drone_agent.policy loads torch (seconds): only a drone that needs it waits
            from . import policy as network_policy
            from .actor_numpy import NumpyActor
            self._network_policy = network_policy
            weights = network_policy.DEFAULT_WEIGHTS if weights is None else weights
            try:
                # decisions run the numpy actor: the same numbers, a fraction of the time
                self.actor = NumpyActor(network_policy.load_policy(weights))
            except Exception as err:  # noqa: BLE001 - torch raises many kinds for a bad file
                raise PolicyError(f"policy weights {weights}: not a viewpoint policy's "
                                  f"state_dict ({type(err).__name__}: "
                                  f"{str(err).splitlines()[0][:120]})") from None

    def decide(self, poses: dict[str, np.ndarray], estimates, shared) -> np.ndarray:
        """:meth:`choose` from this drone's tracker ``estimates`` (a
        :class:`camera_agent.manager.TrackEstimates`) and its
        :class:`drone_agent.sharing.SharedBeliefs`."""
        belief, latest = shared.beliefs(estimates.global_ids)
        return self.choose(poses, estimates.x[:, :2], estimates.x[:, 5:7], belief, latest)

    def choose(self, poses: dict[str, np.ndarray], person_xy: np.ndarray,
               person_velocity: np.ndarray, belief: np.ndarray, latest: np.ndarray
               ) -> np.ndarray:
        """The viewpoint (x, y, z, yaw_deg) to fly to.  ``poses``: (x, y, yaw in radians)
        of this drone and of the team drones it knows to be flying (on the mesh: those
        with a fresh pose); the people (n, 2) with their global beliefs (n, G) and this
        drone's latest classifier outputs (n, G)."""
        if self.policy == "hover":
            return self.hover.copy()
        if self.drone_id not in poses:
            raise ValueError(f"{self.drone_id}: its own pose is needed to choose a viewpoint")
        flying = [d for d in self.team if d in poses]
        me = flying.index(self.drone_id)
        all_poses = np.stack([np.asarray(poses[d], dtype=float) for d in flying])
        if self.policy == "greedy":
            views, found = greedy_viewpoints(
                all_poses, person_xy, person_velocity,
                belief.max(axis=1) <= CLASSIFIED_THRESHOLD, lead_s=STEP_S,
                orbit_step_rad=ORBIT_SPEED_M_S * STEP_S / GREEDY_STANDOFF_M)
            view = views[me]
        else:
            others = np.delete(all_poses, me, axis=0)
            obs = self._network_policy.encode_observation(
                person_xy, person_velocity, belief, latest, all_poses[me],
                other_drone_poses=others, other_drone_first=np.arange(len(flying) - 1) < me)
            view = self.actor.recommend_viewpoint(obs, all_poses[me])
        return np.array([view[0], view[1], self.height, np.degrees(view[2])])
