"""MetaUrban's PointNav / SocialNav episode metrics: SR, SPL, Cost, SNS, RC.

Definitions follow MetaUrban's evaluation (paper §IV-A):

- success S = route completion > 0.95 and the agent never left the route corridor;
- SPL = S · L_ref / max(L, L_ref), L the path length actually driven (metres);
- Cost = per-step contact flags (object + pedestrian + building) summed over the episode;
- STL = S · min(1, T_ref / T), T_ref the expert's time on the same episode (steps);
- PSC = fraction of steps in which every pedestrian is at least 0.5 m from the agent;
- SNS = (STL + PSC) / 2;
- RC = completed fraction of the reference route, in [0, 1].

Dataset-level numbers are plain means over episodes.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

SUCCESS_COMPLETION = 0.95
PERSONAL_SPACE_M = 0.5


@dataclasses.dataclass(frozen=True)
class EpisodeRecord:
    """What an episode leaves behind for scoring.

    route_completion: final completed fraction of the reference route, [0, 1].
    out_of_corridor: the episode ended by leaving the 5 m route corridor.
    driven_length_m: arc length of the path the agent drove, metres.
    reference_length_m: arc length of the reference route, metres.
    steps: decision steps taken (T), >= 1.
    expert_steps: the expert's decision steps on the same episode (T_ref).
    contacts: (T, 3) per-step contact flags, columns object, pedestrian, building.
    min_pedestrian_distance_m: (T,) per-step clearance to the closest pedestrian
        (agent footprint to pedestrian disc), +inf where there are none.
    """

    route_completion: float
    out_of_corridor: bool
    driven_length_m: float
    reference_length_m: float
    steps: int
    expert_steps: int
    contacts: np.ndarray
    min_pedestrian_distance_m: np.ndarray


def succeeded(route_completion: float, out_of_corridor: bool) -> bool:
    """MetaUrban's success: more than ``SUCCESS_COMPLETION`` of the route completed without
    leaving its corridor."""
    return bool(route_completion > SUCCESS_COMPLETION and not out_of_corridor)


def episode_metrics(record: EpisodeRecord) -> dict[str, float]:
    """Per-episode metrics as a dict of floats: success, spl, cost, stl, psc, sns, rc."""
    contacts = np.asarray(record.contacts)
    clearance = np.asarray(record.min_pedestrian_distance_m, dtype=np.float64)
    if contacts.ndim != 2 or contacts.shape[1] != 3:
        raise ValueError(f"contacts: expected shape (T, 3), got {contacts.shape}")
    if clearance.shape != (contacts.shape[0],):
        raise ValueError(
            f"min_pedestrian_distance_m: expected shape ({contacts.shape[0]},), got {clearance.shape}")
    if record.steps < 1 or record.expert_steps < 1:
        raise ValueError(f"steps and expert_steps must be >= 1, got {record.steps}, {record.expert_steps}")
    if record.reference_length_m <= 0:
        raise ValueError(f"reference_length_m must be > 0, got {record.reference_length_m}")
    rc = float(np.clip(record.route_completion, 0.0, 1.0))
    success = float(succeeded(rc, record.out_of_corridor))
    spl = success * record.reference_length_m / max(record.driven_length_m, record.reference_length_m)
    cost = float(np.sum(contacts.astype(bool)))
    stl = success * min(1.0, record.expert_steps / record.steps)
    psc = float(np.mean(clearance >= PERSONAL_SPACE_M)) if clearance.size else 1.0
    return {"success": success, "spl": float(spl), "cost": cost, "stl": float(stl), "psc": psc,
            "sns": 0.5 * (stl + psc), "rc": rc}


def aggregate(per_episode: Sequence[dict[str, float]]) -> dict[str, float]:
    """Dataset metrics (means over episodes): sr, spl, sns, cost, rc, stl, psc."""
    if not per_episode:
        raise ValueError("per_episode: expected at least one episode, got none")
    mean = lambda key: float(np.mean([m[key] for m in per_episode]))  # noqa: E731
    return {"sr": mean("success"), "spl": mean("spl"), "sns": mean("sns"), "cost": mean("cost"),
            "rc": mean("rc"), "stl": mean("stl"), "psc": mean("psc")}
