"""How evaluated episodes of the insertion end: success, on the rim, or stalled in the pocket."""

from __future__ import annotations

__all__ = ["failure_modes"]


def failure_modes(episodes: list[dict], cube_size: float = 0.035) -> dict[str, int]:
    """How evaluated episodes ended, from their final interest pose in T (``evaluate``'s per-episode dicts).

    ``success``; ``rim``: not inserted and more than 1.5 cube sizes above the inserted pose, i.e. resting on
    (or held above) the pocket's walls, the lateral failure; ``stall``: inside the pocket but not inserted
    (jammed or creeping: too little force or a tilt). Episodes without a final pose are not counted.
    """
    modes = {"success": 0, "rim": 0, "stall": 0}
    for episode in episodes:
        pose = episode.get("final_interest_pose")
        if pose is None:
            continue
        if episode["success"]:
            modes["success"] += 1
        else:
            modes["rim" if pose[2] > 1.5 * cube_size else "stall"] += 1
    return modes
