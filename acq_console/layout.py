"""The Foxglove layout that shows a whole lab from the bridge's topics.

``docs/foxglove-layout.json`` is :func:`lab_layout` for the default client ids
(each device's name, as ``handle demo`` and the local lab use);
``handle live --write-layout FILE --ids polhemus=tracker,...`` writes one for
other ids. Panels come from the live views table (:data:`.views.VIEWS`): the
pose streams' stations in 3D (the Liberty's), the image streams as images (the
taxel maps, and the camera's live pictures), the plots each stream's view names (glove joints, Liberty
positions, cube and can accelerations), and the run log.
"""

from __future__ import annotations

from acq_common import messages
from acq_common.errors import ConfigError
from acq_common.extras import import_extra
from formats.catalog import DEVICES, FRAME_DEVICES, STREAMS

from .live import LOG_TOPIC, image_topic, json_topic, pose_topic, source_frame
from .views import VIEWS

LAYOUT_DEVICES = DEVICES + FRAME_DEVICES  # the devices the layout shows (a camera's pictures too)


def default_ids() -> dict[str, str]:
    """The client ids of ``handle demo``: each device's name, and its first camera's for the camera."""
    from replay.demo import CAMERA_IDS

    return {**{d: d for d in DEVICES}, **{d: CAMERA_IDS[0] for d in FRAME_DEVICES}}


def parse_ids(text: str) -> dict[str, str]:
    """``"polhemus=tracker,rubik=cube"`` -> device -> client id (the others keep the device's name)."""
    ids = default_ids()
    for part in filter(None, (p.strip() for p in text.split(","))):
        device, sep, cid = part.partition("=")
        if not sep or device not in ids:
            raise ConfigError(f"--ids {part!r}: give DEVICE=ID with DEVICE one of {', '.join(LAYOUT_DEVICES)}")
        ids[device] = messages.check_name(cid, "client id")
    return ids


def lab_layout(ids: dict[str, str] | None = None) -> str:
    """The layout as Foxglove's JSON (deterministic: the same ids give the same text)."""
    fl = import_extra("foxglove.layouts", "the Foxglove layout")

    ids = ids or default_ids()
    three_ds, images, plots = [], [], []
    for stream, view in VIEWS.items():
        cid = ids.get(stream.split("/", 1)[0])
        if cid is None:
            continue
        if view.pictures:  # a frame stream: its panel, if the view names one, and no values
            if view.title:
                images.append(fl.ImagePanel(title=view.title, config=fl.ImageConfig(
                    image_mode=fl.ImageModeConfig(image_topic=image_topic(cid, stream)))))
            continue
        spec = STREAMS[stream]
        if view.poses:
            topics = {pose_topic(cid, s): {"visible": True} for s in range(1, spec.shape[0] + 1)}
            three_ds.append(fl.ThreeDeePanel(title=view.title, config=fl.ThreeDeeConfig(
                follow_tf=source_frame(cid), topics=topics)))
        if view.image is not None:
            images.append(fl.ImagePanel(title=view.title, config=fl.ImageConfig(
                image_mode=fl.ImageModeConfig(image_topic=image_topic(cid, stream)))))
        for p in view.plots:
            series = [fl.PlotSeries(value=f"{json_topic(cid, stream)}.{path}", label=path.rsplit(".", 1)[-1])
                      for path in p.paths]
            plots.append(fl.PlotPanel(title=p.title, config=fl.PlotConfig(
                paths=series, show_legend=True, following_view_width=10.0)))
    log_panel = fl.LogPanel(title="Runs, warnings, notes", config=fl.LogConfig(topic_to_render=LOG_TOPIC))

    def column(items, proportions=None):
        return fl.SplitContainer(direction="column", items=[
            fl.SplitItem(proportion=(proportions or [1] * len(items))[i], content=c) for i, c in enumerate(items)])

    layout = fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=2, content=column([*three_ds, log_panel], [2] * len(three_ds) + [1])),
        fl.SplitItem(proportion=1, content=column(images)),
        fl.SplitItem(proportion=2, content=column(plots)),
    ]))
    return layout.to_json() + "\n"
