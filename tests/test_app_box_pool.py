"""Slot A's kept box drawings (`app.box_pool`) on a stand-in scene: a toggle back is a visibility flip, a new
drawing swaps with the shown one and keeps it hidden, and only drawings of the same frame, threshold and
classes are kept, at most POOL_SIZE."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from app import scene_draw
from app.box_pool import POOL_SIZE, BoxPool
from lirafusion.data.frame import Boxes


@dataclass
class Node:
    points: np.ndarray
    visible: bool


class Scene:
    """The part of viser's scene API the pool uses; records what was sent."""

    def __init__(self):
        self.nodes: dict[str, Node] = {}
        self.sent: list[str] = []

    def add_line_segments(self, name, points, colors, thickness, thickness_units, visible=True):
        self.nodes[name] = Node(points, visible)
        self.sent.append(f"add {name}")

    def remove_by_name(self, name):
        if self.nodes.pop(name, None) is not None:
            self.sent.append(f"remove {name}")

    def get_handle_by_name(self, name):
        return self.nodes.get(name)


@dataclass
class Pred:
    sample_token: str


def _boxes(n: int, speed: float = 3.0) -> Boxes:
    x = np.arange(n, dtype=np.float64) * 5.0
    return Boxes(np.stack([x, x, np.zeros(n)], 1), np.tile([4.0, 2.0, 1.5], (n, 1)), np.zeros(n),
                 np.tile([speed, 0.0], (n, 1)), np.zeros(n, np.int64), np.full(n, 0.5, np.float32))


def _shown(scene: Scene) -> list[str]:
    return [n for n, node in scene.nodes.items() if node.visible and n.startswith(f"{scene_draw.NODE_BOXES}/")]


def test_a_toggle_back_is_a_flip_and_a_new_drawing_keeps_the_old_one_hidden():
    scene, view = Scene(), (0.3, None)
    pool = BoxPool(scene, "pred", (230, 159, 0))
    on, off = Pred("t0"), Pred("t0")
    pool.show(on, view, _boxes(3))
    scene.sent.clear()
    counts = pool.show(off, view, _boxes(2))
    assert counts.segments == 2 * scene_draw.SEGMENTS_PER_BOX and counts.arrows == 2
    assert len(_shown(scene)) == 1 and len([n for n in scene.nodes if "/boxes/" in n]) == 2, "the old one kept, hidden"
    np.testing.assert_array_equal(pool.handle(scene_draw.NODE_BOXES).points, scene_draw.box_segments(_boxes(2)))
    scene.sent.clear()
    counts = pool.show(on, view, _boxes(3))
    assert scene.sent == [] and pool.flips == 1, "a flip sends no segments"
    assert counts.segments == 3 * scene_draw.SEGMENTS_PER_BOX
    np.testing.assert_array_equal(pool.handle(scene_draw.NODE_BOXES).points, scene_draw.box_segments(_boxes(3)))
    assert pool.show(on, view, _boxes(3)) == counts and scene.sent == [], "the shown drawing again: nothing sent"
    scene.sent.clear()
    pool.show(off, view, _boxes(2), flip=False)  # kept, but drawn anew (labels come with it as new nodes)
    adds = [m for m in scene.sent if m.startswith("add ")]
    assert pool.flips == 1 and len(adds) == 2, "the new drawing's boxes and arrows only: the shown one not re-sent"
    assert len([n for n in scene.nodes if "/boxes/" in n]) == 1 and len(_shown(scene)) == 1
    np.testing.assert_array_equal(pool.handle(scene_draw.NODE_BOXES).points, scene_draw.box_segments(_boxes(2)))


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="at least 1"):
        BoxPool(Scene(), "pred", (230, 159, 0), size=0)
    with pytest.raises(ValueError, match="root"):
        BoxPool(Scene(), "pred", (230, 159, 0)).handle("/labels")


def test_only_the_frames_and_views_drawings_are_kept_at_most_pool_size():
    scene = Scene()
    pool = BoxPool(scene, "pred", (230, 159, 0))
    preds = [Pred("t0") for _ in range(POOL_SIZE + 2)]
    for p in preds:
        pool.show(p, (0.3, None), _boxes(2))
    assert len([n for n in scene.nodes if "/boxes/" in n]) == POOL_SIZE
    pool.show(preds[-1], (0.5, None), _boxes(1))  # another threshold: a new drawing, nothing else kept
    assert list(scene.nodes) == [pool._names(pool._shown)[0], pool._names(pool._shown)[1]]
    pool.show(Pred("t1"), (0.5, None), _boxes(1))  # another frame: the old frame's drawing is not kept
    assert len([n for n in scene.nodes if "/boxes/" in n]) == 1
    pool.hide()
    assert _shown(scene) == [] and pool.handle(scene_draw.NODE_BOXES) is None and len(scene.nodes) == 2
    pool.clear()
    assert scene.nodes == {}
