"""Slot A's recent box drawings kept in the tab's 3D scene, hidden, so that toggling back to a setting shown
moments ago is a visibility flip instead of new scene nodes.

viser's client applies a message batch at the start of a frame and renders that frame at once: a visibility
change is in it, while a node added by the batch is mounted by React after that frame and first drawn in the
next one. In headless Chromium's software WebGL a frame of a demo scene is 0.2–0.35 s (5 LiDAR sweeps; keyframe
0's single sweep is cheaper), so a flip shows the boxes one such frame sooner (docs/design.md §4, "where a
toggle's time goes"). What is drawn is exactly what a fresh drawing would be: an entry is reused
only for the same prediction object under the same score threshold and classes.

A drawing that replaces the shown one is added under a new name while the shown one is removed (both are
React changes, so they swap in the same frame: no blink) and re-sent hidden under a name of its own, if it was
drawn for the same frame under the same threshold and classes; otherwise it is dropped with every other
hidden one (a frame step or a threshold drag sends nothing extra). A drawing made anew (`flip` False: labels,
highlights) drops the shown one instead of re-sending it: what comes with it is new nodes anyway, so a kept
copy would only double the toggle's payload.
"""

from __future__ import annotations

from dataclasses import dataclass

from app import scene_draw
from app.prediction import Prediction
from lirafusion.data.frame import Boxes

View = tuple[float, frozenset[str] | None]  # (score threshold, classes) a drawing was made under

POOL_SIZE = 4  # drawings per tab: the shown one and three to go back to (a few KiB each in the page)


@dataclass(eq=False)  # identity: list.remove / `in` must not compare the boxes' arrays
class _Entry:
    prediction: Prediction  # the one drawn (identity: cached results are the same object)
    view: View
    boxes: Boxes
    serial: int  # its nodes' name suffix
    counts: scene_draw.DrawCounts


class BoxPool:
    def __init__(self, scene, kind: str, color: tuple[int, int, int], size: int = POOL_SIZE):
        if size < 1:
            raise ValueError(f"BoxPool size must be at least 1 (the shown drawing), got {size}")
        self.scene, self.kind, self.color, self.size = scene, kind, color, size
        self._entries: list[_Entry] = []  # least recently shown first; the shown one last
        self._shown: _Entry | None = None
        self._serial = 0
        self.flips = 0  # drawings shown by a visibility flip (tests)

    def _names(self, e: _Entry) -> tuple[str, str]:
        return (f"{scene_draw.NODE_BOXES}/{self.kind}~{e.serial}", f"{scene_draw.NODE_VELOCITY}/{self.kind}~{e.serial}")

    def _draw(self, e: _Entry, visible: bool) -> None:
        boxes_node, velocity_node = self._names(e)
        counts = scene_draw.draw_boxes(self.scene, self.kind, e.boxes, self.color, False, boxes_node, visible)
        counts.arrows = scene_draw.draw_velocities(self.scene, self.kind, e.boxes, self.color, velocity_node, visible)
        e.counts = counts

    def _set_visible(self, e: _Entry, visible: bool) -> None:
        for name in self._names(e):
            h = self.scene.get_handle_by_name(name)
            if h is not None:
                h.visible = visible

    def _remove(self, e: _Entry) -> None:
        for name in self._names(e):
            self.scene.remove_by_name(name)

    def show(self, prediction: Prediction, view: View, boxes: Boxes, flip: bool = True) -> scene_draw.DrawCounts:
        """Show `boxes` (the filtered boxes of `prediction` under `view`); what is drawn. `flip` False: draw it
        anew even if kept (what changes with it is drawn as new nodes, a frame later: labels, highlights)."""
        shown = self._shown
        if shown is not None and shown.prediction is prediction and shown.view == view:
            return shown.counts
        hit = next((e for e in self._entries if e.prediction is prediction and e.view == view), None)
        if hit is not None and not flip:
            self._remove(hit)
            self._entries.remove(hit)
            hit = None
        if hit is not None:
            self._set_visible(hit, True)
            if shown is not None:
                self._set_visible(shown, False)
            self._entries.remove(hit)
            self._entries.append(hit)
            self._shown = hit
            self.flips += 1
            return hit.counts
        token = getattr(prediction, "sample_token", None)
        stale = [e for e in self._entries if e.view != view or getattr(e.prediction, "sample_token", None) != token]
        if shown is not None and not flip and shown not in stale:
            stale.append(shown)  # drawn anew with new nodes: a hidden copy would double the payload
        for e in stale:
            self._remove(e)  # another frame's or another threshold's: not worth keeping in the page
            self._entries.remove(e)
        if shown is not None and shown in self._entries:
            self._remove(shown)  # swapped with the new drawing in one React commit, then kept hidden
            shown.serial = self._next_serial()
            self._draw(shown, visible=False)
        entry = _Entry(prediction, view, boxes, self._next_serial(), scene_draw.DrawCounts())
        self._draw(entry, visible=True)
        self._entries.append(entry)
        self._shown = entry
        while len(self._entries) > self.size:
            self._remove(self._entries.pop(0))
        return entry.counts

    def hide(self) -> None:
        """No drawing shown; the kept ones stay for a toggle back (a model change whose result is pending)."""
        if self._shown is not None:
            self._set_visible(self._shown, False)
            self._shown = None

    def clear(self) -> None:
        """No drawing shown and none kept (no prediction, predictions hidden, a new frame)."""
        for e in self._entries:
            self._remove(e)
        self._entries.clear()
        self._shown = None

    def _next_serial(self) -> int:
        self._serial += 1
        return self._serial

    def handle(self, root: str):
        """The shown drawing's node under `root` (`NODE_BOXES` or `NODE_VELOCITY`), or None."""
        roots = (scene_draw.NODE_BOXES, scene_draw.NODE_VELOCITY)
        if root not in roots:
            raise ValueError(f"BoxPool.handle: root {root!r} is not one of {roots}")
        if self._shown is None:
            return None
        name = self._names(self._shown)[roots.index(root)]
        return self.scene.get_handle_by_name(name)
