"""The Foxglove layout shipped for ``export --foxglove`` files and ``run --live``.

3D panel (OCT frame: tool, fibre face, capsule models, point clouds, paths),
distance plots (distance, estimate, set-point; error in µm), the centre
B-scans and the A-scan M-mode, the log, joints and IOP: the topics of
:mod:`capsule_actors.commands._foxglove`.
"""

from __future__ import annotations

from typing import Any


def _plot(title: str, *series: tuple[str, str]) -> Any:
    import foxglove.layouts as fl

    return fl.PlotPanel(title=title, config=fl.PlotConfig(
        paths=[fl.PlotSeries(value=value, label=label) for value, label in series]))


def _split(direction: str, *items: tuple[float, Any]) -> Any:
    import foxglove.layouts as fl

    return fl.SplitContainer(direction=direction, items=[
        fl.SplitItem(proportion=p, content=c) for p, c in items])


def layout() -> Any:
    import foxglove.layouts as fl

    scene = fl.ThreeDeePanel(title="tool in the eye (OCT frame)",
                             config=fl.ThreeDeeConfig(follow_tf="oct"))
    distance = _plot("tool-to-tissue distance (µm)",
                     ("/distance.distance_um", "tracker"),
                     ("/distance_estimate.distance_um", "Kalman estimate"),
                     ("/setpoint.setpoint_um", "set-point"))
    error = _plot("distance error during cleaning (µm)",
                  ("/distance_error.error_um", "tracker - set-point"),
                  ("/distance_error.estimate_error_um", "estimate - set-point"))
    d3 = _plot("d3 (mm)", ("/joints/measured.d3_mm", "measured"),
               ("/joints/commanded.d3_mm", "commanded"))
    iop = _plot("IOP (mmHg)", ("/iop.iop_mmhg", "IOP"))
    bscan = fl.ImagePanel(title="V-scan centre B-scan (x)", config=fl.ImageConfig(
        image_mode=fl.ImageModeConfig(image_topic="/vscan/bscan_x")))
    mmode = fl.ImagePanel(title="A-scan M-mode", config=fl.ImageConfig(
        image_mode=fl.ImageModeConfig(image_topic="/ascan/mmode")))
    log = fl.LogPanel(title="supervisor and procedure", config=fl.LogConfig(
        topic_to_render="/log"))
    left = _split("column", (3, scene), (1, log))
    middle = _split("column", (1, distance), (1, error), (1, d3), (1, iop))
    right = _split("column", (1, bscan), (1, mmode))
    return fl.Layout(content=_split("row", (2, left), (2, middle), (1.2, right)))


def layout_json() -> str:
    return layout().to_json() + "\n"
