"""What a simulated camera sees: the simulated world of the other simulators, drawn.

The picture follows the same world as the glove, the tactile pad and the tracker at
every instant (``acq_synthetic.worlds``, world time = host wall clock): for ``grasp`` the
hand, its five fingers bent as the glove's joints say and the palm's pressure as a
heat map; for ``softness`` the two-material object seen from above with the
fingertip where the tracker's station 1 is, its disc growing with the press, and
the pad's pressure. A depth view gives the same scene in millimetres.
"""

from __future__ import annotations

import numpy as np

from acq_synthetic.worlds import SCENARIO_DEVICES, make_world
from formats.catalog import CYBERGLOVE_SENSORS_22

SCENES = ("grasp", "softness")
FAR_MM, NEAR_MM = 900, 450  # depth of the table and of the hand
_FINGERS = ("thumb", "index", "middle", "ring", "little")
_JOINT = {name: i for i, name in enumerate(CYBERGLOVE_SENSORS_22)}


class CameraScene:
    """Pictures of one world (``scenario``, ``seed``, or a ``world`` given) at world times (s)."""

    def __init__(self, scenario: str = "grasp", *, seed: int = 0, world=None) -> None:
        if scenario not in SCENES:
            raise ValueError(f"the camera draws the scenes {', '.join(SCENES)}, not {scenario!r}")
        self.scenario = scenario
        self.world = world if world is not None else make_world(scenario, seed=seed)
        self.streams = SCENARIO_DEVICES[scenario]

    def _sample(self, name: str, t_world: float) -> np.ndarray:
        return self.world.block(name, np.array([t_world]))[0]

    def colour(self, t_world: float, width: int, height: int) -> np.ndarray:
        """The picture at world time ``t_world``: ``height x width x 3`` uint8."""
        img = np.empty((height, width, 3), np.uint8)
        img[:] = (60, 64, 70)
        pressure = self._sample("tekscan/pressure", t_world)
        if self.scenario == "grasp":
            self._hand(img, self._sample("cyberglove/joints", t_world))
        else:
            self._press(img, self._sample("polhemus/pose", t_world))
        _heat(img, pressure)
        return img

    def depth(self, t_world: float, width: int, height: int) -> np.ndarray:
        """The depth picture at world time ``t_world``: ``height x width`` uint16, millimetres."""
        grey = self.colour(t_world, width, height).mean(axis=2)
        return (FAR_MM - (grey / 255.0) * (FAR_MM - NEAR_MM)).astype(np.uint16)

    def _hand(self, img: np.ndarray, joints: np.ndarray) -> None:
        h, w = img.shape[:2]
        palm = (int(h * 0.55), int(h * 0.8), int(w * 0.25), int(w * 0.6))
        img[palm[0] : palm[1], palm[2] : palm[3]] = (224, 172, 140)
        fw = (palm[3] - palm[2]) // 6
        for k, finger in enumerate(_FINGERS):
            flex = sum(float(joints[_JOINT[f"{finger}_{j}"]]) for j in ("mcp", "pip", "ip") if f"{finger}_{j}" in _JOINT)
            flex /= 2 * 254.0  # about 0 straight .. 1 fully bent
            length = int((h * 0.4) * (1.0 - 0.8 * min(flex, 1.0)))
            x0 = palm[2] + k * (palm[3] - palm[2] - fw) // 4
            img[max(0, palm[0] - length) : palm[0], x0 : x0 + fw * 2 // 3] = (232, 184, 150)

    def _press(self, img: np.ndarray, pose: np.ndarray) -> None:
        h, w = img.shape[:2]
        obj = (int(h * 0.3), int(h * 0.7), int(w * 0.15), int(w * 0.75))
        mid = (obj[2] + obj[3]) // 2
        img[obj[0] : obj[1], obj[2] : mid] = (120, 170, 220)  # soft half
        img[obj[0] : obj[1], mid : obj[3]] = (140, 100, 60)  # hard half
        x, y, z = (float(v) for v in pose[0, :3])
        if not np.isfinite([x, y, z]).all():
            return
        cx = int(obj[2] + (x - 20.0) / 8.0 * (obj[3] - obj[2]))  # the object spans x 20..28 cm, y 0..4 cm
        cy = int(obj[0] + (y / 4.0) * (obj[1] - obj[0]))
        r = int(8 + 6 * max(0.0, 2.0 - abs(z)))
        yy, xx = np.ogrid[:h, :w]
        img[(yy - cy) ** 2 + (xx - cx) ** 2 <= r * r] = (236, 190, 160)


def _heat(img: np.ndarray, pressure: np.ndarray) -> None:
    """The pad's 361 elements as a 19 x 19 heat map in the top right corner."""
    h, w = img.shape[:2]
    cell = max(1, min(h, w) // 60)
    grid = np.zeros(19 * 19, np.uint8)
    grid[: len(pressure)] = pressure[: 19 * 19]
    patch = np.repeat(np.repeat(grid.reshape(19, 19), cell, 0), cell, 1)
    y0, x0 = cell, w - 19 * cell - cell
    img[y0 : y0 + patch.shape[0], x0 : x0 + patch.shape[1], 0] = patch
    img[y0 : y0 + patch.shape[0], x0 : x0 + patch.shape[1], 1] = patch // 3
    img[y0 : y0 + patch.shape[0], x0 : x0 + patch.shape[1], 2] = 0
