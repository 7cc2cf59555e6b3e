"""The Foxglove layout that shows a whole lab from the bridge's topics.

``docs/foxglove-layout.json`` is :func:`lab_layout` for the default client ids
(each device's name, as ``handle demo`` and the local lab use);
``handle live --write-layout FILE --ids polhemus=tracker,...`` writes one for
other ids. Panels: the Liberty stations in 3D, the taxel maps as images, the
glove joints, cube and can accelerations and Liberty positions as plots, and
the run log.
"""

from __future__ import annotations

from acq_common import protocol as P
from acq_common.errors import ConfigError
from formats.catalog import DEVICES, POLHEMUS_MAX_STATIONS

from .live import LOG_TOPIC, image_topic, json_topic, pose_topic, source_frame
from acq_common.extras import import_extra

GLOVE_PLOTTED = ("thumb_mcp", "index_mcp", "middle_mcp", "ring_mcp", "little_mcp", "wrist_flexion")


def parse_ids(text: str) -> dict[str, str]:
    """``"polhemus=tracker,rubik=cube"`` -> device -> client id (the others keep the device's name)."""
    ids = {d: d for d in DEVICES}
    for part in filter(None, (p.strip() for p in text.split(","))):
        device, sep, cid = part.partition("=")
        if not sep or device not in ids:
            raise ConfigError(f"--ids {part!r}: give DEVICE=ID with DEVICE one of {', '.join(DEVICES)}")
        ids[device] = P.check_name(cid, "client id")
    return ids


def lab_layout(ids: dict[str, str] | None = None) -> str:
    """The layout as Foxglove's JSON (deterministic: the same ids give the same text)."""
    fl = import_extra("foxglove.layouts", "the Foxglove layout")

    ids = ids or {d: d for d in DEVICES}
    tracker, glove, grip, cube, can = (ids[d] for d in ("polhemus", "cyberglove", "tekscan", "rubik", "sensing_can"))

    def plot(title: str, series: list[tuple[str, str]]):
        return fl.PlotPanel(title=title, config=fl.PlotConfig(
            paths=[fl.PlotSeries(value=v, label=label) for v, label in series],
            show_legend=True, following_view_width=10.0))

    def image(title: str, topic: str):
        return fl.ImagePanel(title=title, config=fl.ImageConfig(image_mode=fl.ImageModeConfig(image_topic=topic)))

    poses = {pose_topic(tracker, s): {"visible": True} for s in range(1, POLHEMUS_MAX_STATIONS + 1)}
    three_d = fl.ThreeDeePanel(title="Liberty stations", config=fl.ThreeDeeConfig(
        follow_tf=source_frame(tracker), topics=poses))
    log_panel = fl.LogPanel(title="Runs, warnings, notes", config=fl.LogConfig(topic_to_render=LOG_TOPIC))
    glove_topic = json_topic(glove, "cyberglove/joints")
    plots = [
        plot("Glove joints (raw)", [(f"{glove_topic}.{j}", j) for j in GLOVE_PLOTTED]),
        plot("Liberty station 1 position (cm)",
             [(f"{json_topic(tracker, 'polhemus/pose')}.s1.{a}", a) for a in "xyz"]),
        plot("Cube acceleration, green face (raw)",
             [(f"{json_topic(cube, 'rubik/accel')}.green.{a}", a) for a in "xyz"]),
        plot("Can acceleration, panel 0 (raw)",
             [(f"{json_topic(can, 'sensing_can/accel')}.p0.{a}", a) for a in "xyz"]),
        plot("Can taxels, panel 0 (raw)",
             [(f"{json_topic(can, 'sensing_can/taxels')}.p0.e{i}", f"e{i}") for i in range(4)]),
    ]
    images = [image("Tekscan Grip", image_topic(grip, "tekscan/pressure")),
              image("Cube taxels", image_topic(cube, "rubik/taxels")),
              image("Can taxels", image_topic(can, "sensing_can/taxels"))]

    def column(items, proportions=None):
        return fl.SplitContainer(direction="column", items=[
            fl.SplitItem(proportion=(proportions or [1] * len(items))[i], content=c) for i, c in enumerate(items)])

    layout = fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=2, content=column([three_d, log_panel], [2, 1])),
        fl.SplitItem(proportion=1, content=column(images)),
        fl.SplitItem(proportion=2, content=column(plots)),
    ]))
    return layout.to_json() + "\n"
