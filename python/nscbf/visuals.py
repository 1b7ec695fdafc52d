"""What the 3D view draws besides the capsules: the Panda's visual meshes (models/meshes/panda, embedded
once per recording), the table and the scenario's boxes, all on /models at t = 0, each frame-locked to
its /tf frame (docs/recording.md)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from nscbf import scenario as scn
from nscbf.plant import TABLE_CENTRE, TABLE_RGBA, TABLE_SIZE

#: Folder of the meshes, beside the URDF they belong to.
MESH_FOLDER = Path("meshes") / "panda"
COLLADA = "model/vnd.collada+xml"
#: link frame -> mesh file (in the link's frame, as franka_description draws it)
LINK_MESHES = {f"panda_link{i}": f"link{i}.dae" for i in range(8)} | {"panda_hand": "hand.dae"}
#: The fingers, closed (finger joints at 0): franka_description's panda_finger_joint1/2 origins, the
#: right finger turned half a turn about z. Pose [x, y, z, qw, qx, qy, qz] in panda_hand.
FINGERS = {"panda_leftfinger": (0.0, 0.0, 0.0584, 1.0, 0.0, 0.0, 0.0),
           "panda_rightfinger": (0.0, 0.0, 0.0584, math.cos(math.pi / 2), 0.0, 0.0, math.sin(math.pi / 2))}
IDENTITY = (0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0)


def robot_models(urdf: str | Path, frames: list[str]) -> list[tuple[str, str, tuple[float, ...], str, bytes]]:
    """The visual meshes for the frames of this robot that have one (none when the meshes are not beside
    the URDF: another robot)."""
    folder = Path(urdf).parent / MESH_FOLDER
    out: list[tuple[str, str, tuple[float, ...], str, bytes]] = []
    for frame, name in LINK_MESHES.items():
        if frame in frames and (folder / name).is_file():
            out.append((f"mesh/{frame}", frame, IDENTITY, COLLADA, (folder / name).read_bytes()))
    if "panda_hand" in frames and (folder / "finger.dae").is_file():
        finger = (folder / "finger.dae").read_bytes()
        out += [(f"mesh/{name}", "panda_hand", pose, COLLADA, finger) for name, pose in FINGERS.items()]
    return out


def scene_boxes(sc: scn.Scenario) -> list[tuple[str, str, tuple[float, ...], tuple[float, ...], tuple[float, ...]]]:
    """The table and the scenario's boxes, each in the frame it is fixed in."""
    boxes = [("table", "world", tuple(TABLE_CENTRE), tuple(TABLE_SIZE), TABLE_RGBA)]
    boxes += [(f"box/{b.name}", b.attach, tuple(b.position), tuple(b.size), tuple(b.rgba)) for b in sc.boxes]
    return boxes


def log_static_scene(recorder: Any, sc: scn.Scenario, frames: list[str]) -> None:
    recorder.log_static_scene(0.0, robot_models(sc.robot.urdf, frames), scene_boxes(sc))
