"""facemorph studio: the Open3D GUI front end (``facemorph studio [INPUT | SESSION]``).

All logic is in :mod:`facemorph.studio` (the engine runs capture on a worker thread); this module
only lays out widgets and copies the newest snapshot into them on the UI thread, through
``gui.Application.instance.post_to_main_thread``. A display update is posted only when the previous
one has been drawn, so a slow display skips display frames and never capture frames.

Layout at 1280x800: the video with the landmark mesh and the error-over-time plot on the left; the 3D
view in the middle (the captured mesh coloured by fit error, the model's reconstruction beside it, the
retarget mesh when one is loaded) with the colour bar and the readout of the vertex under the mouse;
controls and the blendshape list with live weight bars on the right; a status bar at the bottom.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

log = logging.getLogger("facemorph.studio")

LEFT_W, RIGHT_W, STATUS_H = 330, 404, 26
VIDEO_H, PLOT_H, BAR_W, BAR_H = 250, 210, 64, 300
SCROLLBAR_EM = 1.6  # the right panel's right margin, in font heights
#: blendshape rows made up front: the ARKit rig's 51 and the default cap of 60 correctives
MAX_ROWS = 51 + 60
VIEW_LABEL = "captured (error colour)            model"
#: --screenshot: display frames with the meshes before the shot (the compositor shows a frame late),
#: and how long past --quit-after it waits for them before giving up with an error.
SHOT_SETTLE_FRAMES = 3
SCREENSHOT_TIMEOUT_S = 120.0
#: Horizontal offset (cm) between the captured mesh and the model in the 3D view.
SIDE_BY_SIDE_CM = 19.0
CAMERA_FOV_DEG = 30.0
#: Error-plot redraws per second (matplotlib is ~30 ms a draw).
PLOT_HZ = 4.0


class _Row(NamedTuple):
    """One blendshape row's widgets: its box, name, weight bar and value, solo and merge buttons."""

    box: Any
    name: Any
    bar: Any
    value: Any
    solo: Any
    merge: Any


def weight_text(weight: float) -> str:
    """A weight as its row shows it, two decimals: the bar fills at 1, and an overdriven corrective's
    weight past 1 (up to the fit's upper bound) is read here."""
    return f"{weight:4.2f}"


def _o3d():
    import open3d as o3d
    import open3d.visualization.gui as gui
    import open3d.visualization.rendering as rendering

    return o3d, gui, rendering


class StudioWindow:
    def __init__(self, engine_factory, settings, screenshot: Path | None, quit_after: float | None,
                 settings_file: Path | None, solo: str | None = None) -> None:
        o3d, gui, rendering = _o3d()
        self.o3d, self.gui, self.rendering = o3d, gui, rendering
        self.settings = settings
        self.settings_file = settings_file
        self.engine_factory = engine_factory
        self.engine = None
        self.screenshot, self.quit_after = screenshot, quit_after
        self._pending = False
        self._lock = threading.Lock()
        self._display_times: list[float] = []
        self._last_plot = 0.0
        self._solo: int | None = None
        self._solo_name = solo  # a shape to solo once the model has it (--solo)
        self._names_shown: list[str] = []
        self._t_open = time.monotonic()
        self._shot_done = False
        self._frames_drawn = 0  # display frames that showed the meshes (the screenshot waits for them)
        self.failure: str | None = None

        app = gui.Application.instance
        self.window = w = app.create_window("facemorph studio", settings.width, settings.height)
        em = w.theme.font_size
        self.em = em
        w.set_on_layout(self._layout)
        w.set_on_close(self._on_close)

        # left: video, error plot
        self.video = gui.ImageWidget(o3d.geometry.Image(np.full((240, 320, 3), 30, np.uint8)))
        self.plot = gui.ImageWidget(o3d.geometry.Image(np.full((PLOT_H, LEFT_W, 3), 255, np.uint8)))
        self.left = gui.Vert(0.25 * em, gui.Margins(0.25 * em, 0.25 * em, 0.25 * em, 0.25 * em))
        self.left.add_child(self._caption("Video and landmarks"))
        self.left.add_child(self.video)
        self.left.add_child(self._caption("Fit RMS (blue), missed expression (grey), mm"))
        self.left.add_child(self.plot)
        w.add_child(self.left)

        # centre: 3D view, colour bar, readout
        self.scene = gui.SceneWidget()
        self.scene.scene = rendering.Open3DScene(w.renderer)
        self.scene.scene.set_background([1.0, 1.0, 1.0, 1.0])
        self.scene.scene.show_axes(False)
        self.scene.set_on_mouse(self._on_mouse)
        self.mat = rendering.MaterialRecord()
        self.mat.shader = "defaultLit"
        w.add_child(self.scene)
        self.bar = gui.ImageWidget(o3d.geometry.Image(np.full((BAR_H, BAR_W, 3), 255, np.uint8)))
        self._bar_key: tuple | None = None  # (scale mm, threshold mm, colour map) the bar shows
        w.add_child(self.bar)
        self.readout = gui.Label("hover over the captured mesh")
        w.add_child(self.readout)
        self.view_labels = gui.Label(VIEW_LABEL)
        w.add_child(self.view_labels)

        # right: controls and the blendshape list
        # the right margin leaves room for the scroll bar that a long shape list brings (else it covers the
        # last column: the delete buttons and the dropdown arrows)
        self.right = gui.ScrollableVert(0.3 * em, gui.Margins(0.5 * em, 0.5 * em, SCROLLBAR_EM * em, 0.5 * em))
        self._build_controls()
        w.add_child(self.right)

        self.status = gui.Label("starting")
        w.add_child(self.status)
        self._aspect = 1.0
        self._setup_camera()
        self._open(engine_factory)

    # --- widgets ------------------------------------------------------------------------------------

    def _caption(self, text: str):
        lab = self.gui.Label(text)
        lab.text_color = self.gui.Color(0.55, 0.55, 0.6)
        return lab

    def _build_controls(self) -> None:
        gui, em = self.gui, self.em
        r = self.right
        row = gui.Horiz(0.25 * em)
        self.play_btn = gui.Button("Pause")
        self.play_btn.set_on_clicked(self._on_play)
        step = gui.Button("Step")
        step.set_on_clicked(lambda: self.engine and self.engine.step())
        open_btn = gui.Button("Open...")
        open_btn.set_on_clicked(self._on_open_dialog)
        for b in (self.play_btn, step, open_btn):
            b.horizontal_padding_em = 0.5
            row.add_child(b)
        r.add_child(row)

        row = gui.Horiz(0.25 * em)
        neutral = gui.Button("Set neutral now")
        neutral.set_on_clicked(lambda: self._command("set_neutral"))
        add = gui.Button("Add shape")
        add.set_on_clicked(self._on_add_shape)
        for b in (neutral, add):
            b.horizontal_padding_em = 0.5
            row.add_child(b)
        self.add_group = gui.Combobox()
        self.add_group.add_item("whole face")
        row.add_child(self.add_group)
        r.add_child(row)

        self.auto = gui.Checkbox("Automatic generation")
        self.auto.checked = self.settings.auto_generate
        self.auto.set_on_checked(lambda on: self._command("auto", bool(on)))
        r.add_child(self.auto)

        grid = gui.VGrid(2, 0.25 * em)
        def slider(label: str, lo: float, hi: float, value: float, on_change):
            """A labelled DOUBLE slider in the grid, calling ``on_change(float)``."""
            grid.add_child(gui.Label(label))
            widget = gui.Slider(gui.Slider.DOUBLE)
            widget.set_limits(lo, hi)
            widget.double_value = value
            widget.set_on_value_changed(lambda v: on_change(float(v)))
            grid.add_child(widget)
            return widget

        self.threshold = slider("Threshold (mm)", 0.2, 3.0, self.settings.threshold_mm,
                                lambda v: self._command("threshold", v))
        self.filter = slider("Filter cut-off (Hz)", 0.1, 5.0, self.settings.filter_min_cutoff,
                             lambda v: self._command("filter", v))
        self.scale = slider("Error scale (mm)", 0.0, 10.0, self.settings.error_scale_mm,
                            lambda v: self._set_setting("error_scale_mm", v))
        grid.add_child(gui.Label("Colours"))
        self.colours = gui.Combobox()
        from facemorph.render import COLOUR_MAPS

        for name in COLOUR_MAPS:
            self.colours.add_item(name)
        self.colours.selected_text = self.settings.colour_map
        self.colours.set_on_selection_changed(lambda text, i: self._set_setting("colour_map", text))
        grid.add_child(self.colours)
        grid.add_child(gui.Label("Policy"))
        self.policy = gui.Combobox()
        for p in ("default", "paper"):
            self.policy.add_item(p)
        self.policy.selected_text = self.settings.policy
        self.policy.set_on_selection_changed(lambda text, i: self._set_setting("policy", text))
        grid.add_child(self.policy)
        grid.add_child(gui.Label("Vertex groups"))
        self.groups = gui.Combobox()
        for g in ("none", "halves", "three", "five"):
            self.groups.add_item(g)
        self.groups.selected_text = self.settings.groups
        self.groups.set_on_selection_changed(lambda text, i: self._set_setting("groups", text))
        grid.add_child(self.groups)
        r.add_child(grid)
        note = self._caption("Error scale 0: twice the threshold. Policy and groups apply to the next capture.")
        r.add_child(note)

        row = gui.Horiz(0.25 * em)
        target = gui.Button("Load target...")
        target.set_on_clicked(self._on_load_target)
        export = gui.Button("Export...")
        export.set_on_clicked(self._on_export)
        for b in (target, export):
            b.horizontal_padding_em = 0.5
            row.add_child(b)
        r.add_child(row)

        row = gui.Horiz(0.25 * em)
        self.paint = gui.Checkbox("Paint group")
        self.paint.set_on_checked(lambda on: None)
        row.add_child(self.paint)
        self.paint_group = gui.Combobox()
        self.paint_group.add_item("(no model yet)")
        row.add_child(self.paint_group)
        r.add_child(row)
        grid = gui.VGrid(2, 0.25 * em)
        grid.add_child(gui.Label("Brush radius (px)"))
        self.brush = gui.Slider(gui.Slider.INT)
        self.brush.set_limits(4, 60)
        self.brush.int_value = 18
        grid.add_child(self.brush)
        r.add_child(grid)
        r.add_child(self._caption("Drag on the captured mesh to paint; shift-drag erases."))

        r.add_child(self._caption("Blendshapes (name, weight; solo, merge pair, delete)"))
        self.rows = []
        for i in range(MAX_ROWS):
            h = gui.Horiz(0.2 * em)
            name = gui.TextEdit()
            name.set_on_value_changed(lambda text, i=i: self._command("rename", i, text))
            bar = gui.ProgressBar()
            value = gui.Label(weight_text(0.0))
            solo = gui.Button("S")
            solo.horizontal_padding_em = 0.3
            solo.vertical_padding_em = 0.0
            solo.toggleable = True
            solo.set_on_clicked(lambda i=i: self._on_solo(i))
            merge = gui.Button("M")
            merge.horizontal_padding_em = 0.3
            merge.vertical_padding_em = 0.0
            merge.toggleable = True
            merge.set_on_clicked(lambda i=i: self._on_merge(i))
            delete = gui.Button("x")
            delete.horizontal_padding_em = 0.3
            delete.vertical_padding_em = 0.0
            delete.set_on_clicked(lambda i=i: self._command("delete", i))
            for wdg in (name, bar, value, solo, merge, delete):
                h.add_child(wdg)
            h.visible = False
            r.add_child(h)
            self.rows.append(_Row(h, name, bar, value, solo, merge))

    def _layout(self, ctx) -> None:
        gui = self.gui
        r = self.window.content_rect
        w, h = r.width, r.height
        main_h = h - STATUS_H
        self.left.frame = gui.Rect(r.x, r.y, LEFT_W, main_h)
        self.right.frame = gui.Rect(r.x + w - RIGHT_W, r.y, RIGHT_W, main_h)
        cx, cw = r.x + LEFT_W, w - LEFT_W - RIGHT_W
        self.view_labels.frame = gui.Rect(cx + 8, r.y + 4, cw - BAR_W - 16, 24)
        # the colour bar sits beside the 3D view, not over it (a mesh must never hide behind it)
        view_w = cw - BAR_W - 8
        self.scene.frame = gui.Rect(cx, r.y + 28, view_w, main_h - 28 - 30)
        self._aspect = view_w / max(main_h - 58, 1)
        self._setup_camera(self._aspect, getattr(self, "_framed", (0, False))[1])
        self.bar.frame = gui.Rect(cx + cw - BAR_W - 4, r.y + 40, BAR_W, BAR_H)
        self.readout.frame = gui.Rect(cx + 8, r.y + main_h - 28, cw - 16, 26)
        self.status.frame = gui.Rect(r.x + 8, r.y + main_h, w - 16, STATUS_H)

    def _setup_camera(self, aspect: float = 1.0, retarget: bool = False) -> None:
        """Frame both faces (and the retarget mesh) whatever the view's aspect (width / height)."""
        o3d = self.o3d
        left, right = -SIDE_BY_SIDE_CM / 2 - 10, SIDE_BY_SIDE_CM * (2.0 if retarget else 0.5) + 10
        centre = np.array([(left + right) / 2, 0.0, 0.0])
        box = o3d.geometry.AxisAlignedBoundingBox([left, -12, -6], [right, 12, 6])
        self.scene.setup_camera(CAMERA_FOV_DEG, box, centre)
        half = np.tan(np.radians(CAMERA_FOV_DEG) / 2)
        dist = max(12.0 / half, (right - left) / 2 / (half * max(aspect, 1e-3))) + 6.0
        self.scene.look_at(centre, centre + np.array([0.0, 0.0, dist]), [0.0, 1.0, 0.0])
        self._framed = (round(aspect, 2), retarget)

    # --- engine ---------------------------------------------------------------------------------------

    def _open(self, factory) -> None:
        if self.engine is not None:
            self.engine.stop()
        self.scene.scene.clear_geometry()
        self.engine = factory(self._on_snapshot)
        if self.engine is not None:
            self.engine.start()
            self._t_open = time.monotonic()

    def _on_snapshot(self) -> None:
        """Worker thread: post one refresh at a time; frames that arrive meanwhile are skipped."""
        with self._lock:
            if self._pending:
                return
            self._pending = True
        self.gui.Application.instance.post_to_main_thread(self.window, self._refresh)

    def _command(self, name: str, *args) -> None:
        if self.engine is not None:
            self.engine.command(name, *args)

    def _set_setting(self, key: str, value) -> None:
        setattr(self.settings, key, value)

    # --- refresh (UI thread) ----------------------------------------------------------------------------

    def _refresh(self) -> None:
        try:
            self._draw()
        finally:
            with self._lock:
                self._pending = False
        self._maybe_screenshot()

    def _draw(self) -> None:
        o3d = self.o3d
        eng = self.engine
        snap = eng.latest() if eng is not None else None
        now = time.monotonic()
        self._display_times = [t for t in self._display_times if now - t < 2.0] + [now]
        if eng is not None and eng.error is not None:
            self.status.text = f"error: {eng.error}"
        if snap is None:
            return
        if snap.image is not None:
            self.video.update_image(o3d.geometry.Image(np.ascontiguousarray(snap.image)))
        from facemorph.render import colour_bar, error_colours, error_scale_mm

        scale = self.settings.error_scale_mm or error_scale_mm(snap.threshold_mm)
        cmap = self.settings.colour_map
        key = (round(scale, 3), round(snap.threshold_mm, 3), cmap)
        if key != self._bar_key:  # the bar follows the slider, the threshold and the colour map
            self._bar_key = key
            bar = colour_bar(BAR_H, BAR_W, scale, snap.threshold_mm, cmap)
            self.bar.update_image(o3d.geometry.Image(np.ascontiguousarray(bar)))
        if snap.captured is not None and snap.error_cm is not None:
            shift = np.array([SIDE_BY_SIDE_CM / 2, 0.0, 0.0])
            colours = error_colours(snap.error_cm, scale, cmap)
            g = self.paint_group.selected_index
            if self.paint.checked and snap.group_weights is not None and 0 <= g < len(snap.group_weights):
                w = snap.group_weights[g][:, None]  # the soft weight as colour: grey 0 -> orange 1
                colours = (1 - w) * np.array([0.72, 0.72, 0.75]) + w * np.array([1.0, 0.45, 0.05])
            self._mesh("captured", snap.captured - shift, snap.faces, colours)
        model, model_colours, template, template_colours, label = snap.model, None, None, None, VIEW_LABEL
        if model is not None and self._solo is not None and eng.current_model() is not None:
            m = eng.current_model()
            if self._solo < m.n_shapes:
                w = np.zeros(m.n_shapes)
                w[self._solo] = 1.0
                model = m.evaluate(w)
                # as the shapes sheet draws it: each vertex coloured by how far it moves, on one scale
                # for the model's shapes; a named shape beside its adapted template, on the same scale
                motion = self._motion_scale(m)
                model_colours = error_colours(np.linalg.norm(model - m.neutral, axis=1), motion, cmap)
                template = eng.template_shape(self._solo)
                name = m.names[self._solo]
                label = f"captured (error colour)      {name}: motion 0-{motion:g} mm"
                if template is not None:
                    template_colours = error_colours(np.linalg.norm(template - m.neutral, axis=1), motion, cmap)
                    label += "      its template"
        if model is not None:
            self._mesh("model", model + np.array([SIDE_BY_SIDE_CM / 2, 0.0, 0.0]), snap.faces,
                       np.full((len(model), 3), 0.78) if model_colours is None else model_colours)
        if label != self.view_labels.text:
            self.view_labels.text = label
        if template is not None:
            if not self._framed[1]:
                self._setup_camera(self._aspect, True)
            self._mesh("template", template + np.array([SIDE_BY_SIDE_CM * 1.5, 0.0, 0.0]), snap.faces,
                       template_colours)
        elif self.scene.scene.has_geometry("template"):
            self.scene.scene.remove_geometry("template")
        if snap.retarget is not None and template is None:
            if not self._framed[1]:
                self._setup_camera(self._aspect, True)
            rv = snap.retarget
            size = float(np.ptp(rv[:, 1])) or 1.0
            placed = (rv - rv.mean(axis=0)) * (22.0 / size) + [SIDE_BY_SIDE_CM * 1.5 + 4, 0, 0]
            self._mesh("retarget", placed, snap.retarget_faces, np.full((len(rv), 3), 0.85))
        self._last_snap = snap
        if snap.captured is not None or model is not None:
            self._frames_drawn += 1
        self._update_rows(snap)
        if now - self._last_plot > 1.0 / PLOT_HZ:
            self._last_plot = now
            self.plot.update_image(o3d.geometry.Image(np.ascontiguousarray(self._plot_image(snap))))
        disp = (len(self._display_times) - 1) / max(self._display_times[-1] - self._display_times[0], 1e-9) \
            if len(self._display_times) > 1 else 0.0
        rms = snap.history_mm[-1] if len(snap.history_mm) else float("nan")
        state = "paused" if eng.paused else ("finished" if eng.done.is_set() else snap.status or "running")
        gaze = ""
        if snap.gaze is not None:
            d = np.degrees(snap.gaze)
            gaze = f"gaze L {d[0, 0]:+4.0f}/{d[0, 1]:+4.0f} R {d[1, 0]:+4.0f}/{d[1, 1]:+4.0f} deg  |  "
        self.status.text = (f"{state}  |  capture {snap.capture_fps:5.1f} fps  |  display {disp:5.1f} fps  |  "
                            f"frame {snap.frame}  |  {len(snap.names)} shapes  |  RMS {rms:.2f} mm  |  {gaze}"
                            f"threshold {snap.threshold_mm:.2f} mm  |  {Path(eng.source).name}")

    def _mesh(self, name: str, v: np.ndarray, f: np.ndarray, colours: np.ndarray) -> None:
        """Show a mesh under ``name``. Open3D 0.20's ``Scene.update_geometry`` takes point clouds only
        (isl-org/Open3D#5541; in-place tensor-mesh updates are PR #7570, unreleased) and crashes on a
        mesh, so a mesh is replaced: for the 468-vertex face that costs ~1 ms."""
        from facemorph.render import vertex_normals

        o3d = self.o3d
        scene = self.scene.scene
        mesh = o3d.t.geometry.TriangleMesh(o3d.core.Tensor(np.ascontiguousarray(v, np.float32)),
                                           o3d.core.Tensor(np.ascontiguousarray(f, np.int32)))
        mesh.vertex.normals = o3d.core.Tensor(np.ascontiguousarray(vertex_normals(np.asarray(v, np.float64), f),
                                                                   np.float32))
        mesh.vertex.colors = o3d.core.Tensor(np.ascontiguousarray(colours, np.float32))
        if scene.has_geometry(name):
            scene.remove_geometry(name)
        scene.add_geometry(name, mesh, self.mat)

    def _motion_scale(self, model) -> float:
        """The model's one motion scale (mm) for solo views (facemorph.render.shape_scale_mm), kept
        while the model's shapes stay the same."""
        from facemorph.render import shape_scale_mm

        key = (id(model), model.n_shapes)
        if getattr(self, "_motion_key", None) != key:
            self._motion_key, self._motion = key, shape_scale_mm(model.effective_deltas())
        return self._motion

    def _update_rows(self, snap) -> None:
        names = snap.names
        if self._solo_name is not None and self._solo_name in names:
            self._on_solo(names.index(self._solo_name))
            self._solo_name = None
        if names != self._names_shown:
            for i, row in enumerate(self.rows):
                row.box.visible = i < len(names)
                if i < len(names) and row.name.text_value != names[i]:
                    row.name.text_value = names[i]
            if len(names) != len(self._names_shown) or self.paint_group.number_of_items != len(snap.group_names):
                self.add_group.clear_items()
                self.add_group.add_item("whole face")
                for g in snap.group_names:
                    self.add_group.add_item(g)
                if snap.group_names and self.paint_group.number_of_items != len(snap.group_names):
                    self.paint_group.clear_items()
                    for g in snap.group_names:
                        self.paint_group.add_item(g)
                self.window.set_needs_layout()
            self._names_shown = list(names)
        for row, weight in zip(self.rows, snap.weights[: len(names)], strict=False):
            row.bar.value = float(np.clip(weight, 0.0, 1.0))
            text = weight_text(float(weight))
            if row.value.text != text:  # a label's layout costs: set only on change
                row.value.text = text

    def _plot_image(self, snap) -> np.ndarray:
        from facemorph.render import error_plot_image

        signal = snap.history_signal_mm if len(snap.history_signal_mm) == len(snap.history_t) else None
        return error_plot_image(snap.history_t, snap.history_mm, snap.added_t, snap.threshold_mm, (LEFT_W - 8, PLOT_H),
                                signal)

    # --- events -------------------------------------------------------------------------------------------

    def _on_play(self) -> None:
        if self.engine is None:
            return
        if self.engine.paused:
            self.engine.play()
            self.play_btn.text = "Pause"
        else:
            self.engine.pause()
            self.play_btn.text = "Play"

    def _on_add_shape(self) -> None:
        i = self.add_group.selected_index
        self._command("add_shape", None if i <= 0 else i - 1)

    def _on_merge(self, i: int) -> None:
        """Two clicks on "M": the first shape absorbs the second."""
        first = getattr(self, "_merge_first", None)
        if first is None:
            self._merge_first = i
            return
        self._merge_first = None
        for row in self.rows:
            row.merge.is_on = False
        if first != i:
            self._command("merge", first, i)

    def _on_solo(self, i: int) -> None:
        self._solo = None if self._solo == i else i
        for j, row in enumerate(self.rows):
            row.solo.is_on = self._solo == j

    def _screen_distance(self, snap, event) -> np.ndarray:
        """Pixel distance from the mouse to each captured vertex as drawn in the 3D view."""
        cam = self.scene.scene.camera
        frame = self.scene.frame
        pts = np.c_[snap.captured - np.array([SIDE_BY_SIDE_CM / 2, 0.0, 0.0]), np.ones(len(snap.captured))]
        clip = pts @ (np.asarray(cam.get_projection_matrix()) @ np.asarray(cam.get_view_matrix())).T
        ndc = clip[:, :2] / clip[:, 3:4]
        px = np.c_[(ndc[:, 0] + 1) / 2 * frame.width, (1 - ndc[:, 1]) / 2 * frame.height]
        return np.linalg.norm(px - np.array([event.x - frame.x, event.y - frame.y]), axis=1)

    def _on_mouse(self, event):
        gui = self.gui
        ignored = gui.Widget.EventCallbackResult.IGNORED
        snap = getattr(self, "_last_snap", None)
        if snap is None or snap.captured is None or snap.error_cm is None:
            return ignored
        kinds = gui.MouseEvent.Type
        if self.paint.checked and event.type in (kinds.BUTTON_DOWN, kinds.DRAG):
            d = self._screen_distance(snap, event)
            hit = np.flatnonzero(d < self.brush.int_value)
            if len(hit) and self.paint_group.selected_index >= 0:
                erase = event.is_modifier_down(gui.KeyModifier.SHIFT)
                self._command("paint", self.paint_group.selected_index, hit, 0.0 if erase else 1.0)
            return gui.Widget.EventCallbackResult.CONSUMED  # the brush, not the camera
        if event.type != kinds.MOVE:
            return ignored
        d = self._screen_distance(snap, event)
        i = int(np.argmin(d))
        if d[i] < 12:
            self.readout.text = f"vertex {i}: error {snap.error_cm[i] * 10:.2f} mm"
        return ignored

    def _file_dialog(self, kind, title: str, filters: list[tuple[str, str]], done) -> None:
        gui = self.gui
        dlg = gui.FileDialog(kind, title, self.window.theme)
        for ext, desc in filters:
            dlg.add_filter(ext, desc)
        dlg.set_on_cancel(self.window.close_dialog)

        def chosen(path: str) -> None:
            self.window.close_dialog()
            done(path)

        dlg.set_on_done(chosen)
        self.window.show_dialog(dlg)

    def _on_open_dialog(self) -> None:
        from facemorph.studio import StudioEngine

        def done(path: str) -> None:
            self.settings.last_input = path
            self._open(lambda cb: StudioEngine(path, self.settings, cb))

        self._file_dialog(self.gui.FileDialog.OPEN, "Open a clip, image or session",
                          [(".mp4 .mov .avi .mkv .npz .png .jpg", "clips, images, sessions"), ("", "all files")], done)

    def _on_load_target(self) -> None:
        def done(path: str) -> None:
            threading.Thread(target=self._load_target, args=(path,), daemon=True).start()

        self._file_dialog(self.gui.FileDialog.OPEN, "Load a target mesh or rig",
                          [(".obj .ply .off .stl .glb .npz", "meshes and rigs"), ("", "all files")], done)

    def _load_target(self, path: str) -> None:
        from facemorph.studio import load_retarget

        try:
            self.engine.set_retarget(load_retarget(path, self.engine.current_model()))
        except (ValueError, OSError) as exc:
            self._message(f"could not load {path}: {exc}")

    def _on_export(self) -> None:
        def done(path: str) -> None:
            try:
                out = self.engine.export(path)
                self._message(f"exported {out}")
            except (ValueError, OSError) as exc:
                self._message(f"export failed: {exc}")

        self._file_dialog(self.gui.FileDialog.SAVE, "Export (.glb, .csv, or .npz session)",
                          [(".glb", "glTF binary"), (".csv", "weights CSV"), (".npz", "session")], done)

    def _message(self, text: str) -> None:
        log.info("%s", text)
        self.gui.Application.instance.post_to_main_thread(self.window, lambda: setattr(self.status, "text", text))

    # --- screenshot and exit --------------------------------------------------------------------------------

    def _maybe_screenshot(self) -> None:
        """``--quit-after``: quit once that long has passed. With ``--screenshot`` the shot also waits
        for the meshes: a cold first start (Filament's shaders, the driver's caches) can take longer
        than the wait, and a shot of an empty view says nothing. If no frame with the meshes comes
        within :data:`SCREENSHOT_TIMEOUT_S` more, the app quits with an error instead."""
        if self.quit_after is None or self._shot_done:
            return
        waited = time.monotonic() - self._t_open
        if waited < self.quit_after:
            return
        in_time = waited < self.quit_after + SCREENSHOT_TIMEOUT_S
        if self.screenshot is not None and self.engine is not None and self._frames_drawn < SHOT_SETTLE_FRAMES:
            if in_time and self.engine.error is None:
                return
            self.failure = (f"--screenshot: no frame with the meshes was drawn in {waited:.0f} s"
                            if self.engine.error is None else f"--screenshot: {self.engine.error}")
            self._shot_done = True
            self.window.close()
            return
        img = self._grab() if self.screenshot is not None else None
        if img is not None and self.engine is not None and not self._view_on_screen(img):
            # drawn, but the screen still shows an older frame (a loaded machine's compositor is late)
            if in_time:
                return
            self.failure = f"--screenshot: the 3D view was still empty on screen after {waited:.0f} s"
            self._shot_done = True
            self.window.close()
            return
        self._shot_done = True
        if img is not None:
            self.screenshot.parent.mkdir(parents=True, exist_ok=True)
            img.save(self.screenshot)
            log.info("screenshot %s (%dx%d)", self.screenshot, img.width, img.height)
        self.window.close()

    def _grab(self):
        """The window as it is on screen (a PIL image)."""
        from PIL import ImageGrab

        frame = self.window.os_frame
        return ImageGrab.grab(bbox=(frame.x, frame.y, frame.x + frame.width, frame.y + frame.height),
                              xdisplay=os.environ.get("DISPLAY"))

    def _view_on_screen(self, img) -> bool:
        """Whether the grabbed window shows the meshes in its 3D view (not the colour bar)."""
        from facemorph.studio import view_shows_meshes

        v = self.scene.frame
        crop = np.asarray(img.convert("RGB"))[v.y : v.y + v.height, v.x : v.x + v.width]
        return crop.size > 0 and view_shows_meshes(crop)

    def _on_close(self) -> bool:
        if self.engine is not None:
            self.engine.stop()
        from facemorph.studio_settings import save_settings

        try:
            save_settings(self.settings, self.settings_file)
        except OSError as exc:
            log.warning("settings not saved: %s", exc)
        return True


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="facemorph studio", description="the facemorph studio (Open3D GUI)")
    p.add_argument("input", nargs="?", default=None, help="cam:N, a clip, an image folder, or a session .npz")
    p.add_argument("--screenshot", type=Path, default=None,
                   help="save a screenshot of the window (PNG) and quit: once --quit-after has passed (default "
                        "5 s with --screenshot) and the meshes are drawn (an error if they are not within 120 s more)")
    p.add_argument("--quit-after", type=float, default=None, help="quit after this many seconds (default: never)")
    p.add_argument("--settings", type=Path, default=None, help="settings TOML (default: the user's config)")
    p.add_argument("--no-realtime", action="store_true", help="process files as fast as possible")
    p.add_argument("--solo", default=None, metavar="NAME",
                   help="show this shape alone (a named shape beside its adapted template), as the S button does")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="facemorph studio: %(message)s", stream=sys.stderr)
    from facemorph.studio import StudioEngine
    from facemorph.studio_settings import load_settings

    try:
        settings = load_settings(args.settings)
    except ValueError as exc:
        print(f"facemorph studio: error: {exc}", file=sys.stderr)
        return 2
    if args.input is not None:
        src = args.input
        if not src.startswith(("cam:", "sample:")) and not Path(src).exists():
            print(f"facemorph studio: error: {src}: no such file or folder", file=sys.stderr)
            return 2
        settings.last_input = src
    if args.screenshot is not None and args.quit_after is None:
        args.quit_after = 5.0
    _, gui, _ = _o3d()
    gui.Application.instance.initialize()

    def factory(callback):
        if args.input is None:
            return None
        return StudioEngine(args.input, settings, callback, realtime=not args.no_realtime)

    win = StudioWindow(factory, settings, args.screenshot, args.quit_after, args.settings, args.solo)

    def ticker() -> None:  # the quit timer must fire even when no frame arrives
        while not win._shot_done:
            time.sleep(0.25)
            gui.Application.instance.post_to_main_thread(win.window, win._maybe_screenshot)

    if args.quit_after is not None:
        threading.Thread(target=ticker, daemon=True).start()
    gui.Application.instance.run()
    win._shot_done = True  # ends the ticker
    eng = win.engine
    if eng is not None:
        eng.stop()
    code = 0
    if win.failure is not None:
        print(f"facemorph studio: error: {win.failure}", file=sys.stderr)
        code = 2
    elif eng is not None and eng.error is not None:
        print(f"facemorph studio: error: {eng.error}", file=sys.stderr)
        code = 2
    # Everything is saved by now (settings in on_close; sessions only on export). Filament's static
    # destructors can deadlock at interpreter exit on llvmpipe (seen 1 run in 3 under Xvfb), so the
    # process ends here without running them.
    sys.stdout.flush()
    sys.stderr.flush()
    logging.shutdown()
    os._exit(code)


if __name__ == "__main__":
    sys.exit(main())
