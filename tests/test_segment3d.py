"""3D segmentation over the Gaussians: a label seeded on one side covers the far side, stays off its
neighbours, and one --remove click takes out a wrongly included neighbour."""

from __future__ import annotations

import numpy as np
import pytest

from helpers.segment_scenes import SEGMENT_CAMERA as CAMERA
from helpers.segment_scenes import back_pose, front_pose, ligament_scene, scene_run, truth_masks, views


def seed_evidence(model, part):
    from arthrosplat.ar.segment3d import Evidence, view_evidence

    seed = truth_masks(model, part, [0], front_pose()[None])
    fg, bg = view_evidence(model, front_pose()[None], CAMERA.K, CAMERA.width, CAMERA.height, seed, ~seed)
    return Evidence(fg, bg, np.zeros(len(model), bool), np.zeros(len(model), bool)), seed[0]


@pytest.fixture(scope="module")
def scene():
    from arthrosplat.ar.segment3d import visibility

    model, part = ligament_scene()
    seen, eye = visibility(model, views(), CAMERA.K, CAMERA.width, CAMERA.height)
    return model, part, seen, eye


def test_label_from_one_side_covers_the_far_side(scene):
    from arthrosplat.ar.annotate import label_masks
    from arthrosplat.ar.segment3d import neighbour_graph, segment
    from arthrosplat.evaluate.annotation import iou

    model, part, visible, eye = scene
    evidence, seed = seed_evidence(model, part)
    ligament = part == 0
    means = model.means.numpy()
    far = ligament & (means[:, 2] > 5.25) & (np.abs(means[:, 0]) < 1.15)   # the side the seed view cannot see
    assert evidence.fg[far].max() < 0.05 < evidence.fg[ligament].max(), "the far side must be unseen in the seed"
    label = segment(model, evidence, visible, graph=neighbour_graph(model, eye=eye))
    assert label[far].mean() > 0.95, f"far side labelled {label[far].mean():.2f}"
    assert label[ligament].mean() > 0.95
    assert label[part == 1].mean() < 0.01 and label[part == 2].mean() < 0.02
    assert not label[part == 3].any(), "a separate object of the same colour joined the label"
    # Seen from behind, the propagated mask matches the ligament's own silhouette there, while the
    # seed-view-only selection (the old rule) leaves most of it out.
    from arthrosplat.ar.annotate import gaussians_under_mask

    # (The knob of the ligament's colour behind its end comes in: no prompt says otherwise; see
    # the --remove test. It is left out of the comparison.)
    truth = truth_masks(model, part, [0, 4], back_pose()[None])[0]
    ours = label_masks(model, np.nonzero(label)[0], back_pose()[None], CAMERA.K, CAMERA.width, CAMERA.height)[0]
    old_ids, _ = gaussians_under_mask(model, front_pose(), CAMERA.K, CAMERA.width, CAMERA.height, seed)
    old = label_masks(model, old_ids, back_pose()[None], CAMERA.K, CAMERA.width, CAMERA.height)[0]
    knob = truth_masks(model, part, [4], back_pose()[None])[0]
    ours, old, truth = ours & ~knob, old & ~knob, truth & ~knob
    assert truth.sum() > 200
    assert iou(ours, truth) > 0.95
    assert iou(old, truth) < 0.6


@pytest.fixture(scope="module")
def run_folder(tmp_path_factory):
    model, part = ligament_scene()
    return scene_run(tmp_path_factory.mktemp("seg3d") / "run", model), model, part


def test_one_remove_click_takes_out_a_wrongly_included_neighbour(run_folder, tmp_path):
    """A sloppy seed that spills onto the cartilage block next to the ligament: one --remove click on
    the block, on another frame, takes all of it out (also its parts that click's frame does not show)
    and leaves the ligament whole."""
    import shutil

    from arthrosplat.ar.session import ArRun
    from arthrosplat.geometry import invert_pose, project_points
    from arthrosplat.run import RunPaths

    base, model, part = run_folder
    shutil.copytree(base.root, tmp_path / "run")
    session = ArRun(RunPaths(tmp_path / "run"))
    indices, _ = session.trajectory
    seed = truth_masks(model, part, [0, 2], front_pose()[None])[0]
    view = session.view_constraint(int(indices[0]), session.mask_trimap(seed, int(indices[0])), "seed")
    record = session.segment_label("acl", int(indices[0]), view=view)
    label = np.zeros(len(model), bool)
    label[record["gaussians"]] = True
    assert label[part == 2].mean() > 0.9, "the sloppy seed should have taken the block in"
    # The block's centre as seen from behind (frame 1).
    uv, _ = project_points(CAMERA.K, invert_pose(back_pose()), np.array([[1.75, 0.0, 5.0]]))
    record = session.click_edit("acl", int(indices[1]), uv, add=False)
    label = np.zeros(len(model), bool)
    label[record["gaussians"]] = True
    assert label[part == 2].mean() < 0.05, f"{label[part == 2].mean():.2f} of the block is still labelled"
    assert label[part == 0].mean() > 0.95
    assert len(record["hard_bg"]) > 0 and len(record["views"]) == 1 and "remove" in record["edits"][0]
    # The label reloads with its prompt and seeds, and solving again gives the same result.
    again = ArRun(RunPaths(tmp_path / "run"))
    views = again.label_views(again.label("acl"))
    assert [v["kind"] for v in views] == ["seed"]
    resolved = again.solve_label(views, record["hard_fg"], record["hard_bg"])
    assert np.array_equal(np.nonzero(resolved)[0], record["gaussians"])


def test_a_hidden_neighbour_of_the_same_colour_stays_out_and_a_remove_click_keeps_it_out(run_folder, tmp_path):
    """The knob behind the ligament's end has its colour and no prompt evidence. Its colour alone
    used to pull it into the label (issue 25: growth needs evidence); now the surface ties it to the
    seen background more than to the prompt (``reach_probability``), so it stays out, and the
    ligament, far side included, is whole. A --remove click on it (from behind) keeps it out."""
    import shutil

    from arthrosplat.ar.session import ArRun
    from arthrosplat.geometry import invert_pose, project_points
    from arthrosplat.run import RunPaths

    base, model, part = run_folder
    shutil.copytree(base.root, tmp_path / "run")
    session = ArRun(RunPaths(tmp_path / "run"))
    indices, _ = session.trajectory
    seed = truth_masks(model, part, [0], front_pose()[None])[0]
    view = session.view_constraint(int(indices[0]), session.mask_trimap(seed, int(indices[0])), "seed")
    label = np.zeros(len(model), bool)
    label[session.segment_label("acl", int(indices[0]), view=view)["gaussians"]] = True
    assert label[part == 4].mean() < 0.1, f"{label[part == 4].mean():.2f} of the same-coloured knob came in"
    assert label[part == 0].mean() > 0.95
    uv, _ = project_points(CAMERA.K, invert_pose(back_pose()), np.array([[-1.55, -0.1, 6.1]]))
    label[:] = False
    label[session.click_edit("acl", int(indices[1]), uv, add=False)["gaussians"]] = True
    assert label[part == 4].mean() < 0.1, f"{label[part == 4].mean():.2f} of the knob is labelled"
    assert label[part == 0].mean() > 0.95


def test_reach_probability_is_low_across_a_weak_link_to_the_seen_background():
    """A chain of 10 Gaussians (strong edges) with the prompt's evidence at one end; a same-coloured
    patch of 5 joins its other end by one weak edge and the seen background by strong ones."""
    from arthrosplat.ar.segment3d import Graph, reach_probability

    i = np.r_[np.arange(9), 9, np.arange(10, 14), np.arange(10, 15)]
    j = np.r_[np.arange(1, 10), 10, np.arange(11, 15), np.full(5, 15)]
    w = np.r_[np.full(9, 1.0), 0.05, np.full(4, 1.0), np.full(5, 1.0)]
    positive = np.zeros(16, bool)
    positive[0] = True
    negative = np.zeros(16, bool)
    negative[15] = True
    p = reach_probability(Graph(i, j, w, 1.0), positive, negative)
    assert p[0] == 1.0 and p[15] == 0.0
    assert p[1:10].min() > 0.6, p[1:10]          # the chain: the background only past the weak link
    assert p[10:15].max() < 0.1, p[10:15]        # the patch: tied to the background, not the prompt
    alone = reach_probability(Graph(i[:9], j[:9], w[:9], 1.0), positive, negative)
    assert alone[10:15].max() == 0.0             # no edge to the prompt at all: no reach


def test_a_remove_click_of_the_structures_colour_leaves_a_small_seeds_label_whole(scene):
    """A seed that shows 8 px columns of the ligament's end, and a --remove click on the knob of its
    colour: the click's colour is the structure's, so it must not turn the colour model against the
    structure (it did: the label fell from 91 % of the ligament to 6 %, as on the orbit trial)."""
    from arthrosplat.ar.segment3d import Evidence, click_gaussians, neighbour_graph, segment, view_evidence
    from arthrosplat.geometry import invert_pose, project_points

    model, part, visible, eye = scene
    graph = neighbour_graph(model, eye=eye)
    ligament = truth_masks(model, part, [0], front_pose()[None])[0]
    seed = ligament.copy()
    seed[:, np.nonzero(ligament.any(axis=0))[0][0] + 8:] = False
    fg, bg = view_evidence(model, front_pose()[None], CAMERA.K, CAMERA.width, CAMERA.height, seed[None],
                           ~ligament[None])
    evidence = Evidence(fg, bg, np.zeros(len(model), bool), np.zeros(len(model), bool))
    before = segment(model, evidence, visible, graph=graph)
    assert before[part == 0].mean() > 0.85
    uv, _ = project_points(CAMERA.K, invert_pose(back_pose()), np.array([[-1.55, -0.1, 6.1]]))
    evidence.hard_bg[click_gaussians(model, back_pose(), CAMERA.K, CAMERA.width, CAMERA.height, uv)] = True
    after = segment(model, evidence, visible, graph=graph)
    assert after[part == 0].mean() > 0.85, f"{after[part == 0].mean():.2f} of the ligament is left"
    assert after[part == 4].mean() < 0.1


@pytest.mark.parametrize("plateaus", [False, True])
def test_an_add_click_on_a_part_the_prompt_missed_never_shrinks_the_label(scene, plateaus):
    """A seed that shows 8 px columns of the ligament's end, and an --add click on the cartilage block
    it touches (another colour): the click adds the block's surface and takes nothing away. It did:
    the click's Gaussians weighed in the foreground colour model as much as all the evidence, so the
    structure's own colour turned to background and the label fell to the seed (the full-size F trial:
    recall 0.96 → 0.02, ``docs/ar.md``, fifth round)."""
    from arthrosplat.ar.segment3d import (
        Evidence,
        SegmentSettings,
        click_gaussians,
        neighbour_graph,
        segment,
        view_evidence,
    )
    from arthrosplat.geometry import invert_pose, project_points

    model, part, visible, eye = scene
    settings = SegmentSettings(plateaus=plateaus)
    graph = neighbour_graph(model, settings, eye=eye)
    ligament = truth_masks(model, part, [0], front_pose()[None])[0]
    seed = ligament.copy()
    seed[:, np.nonzero(ligament.any(axis=0))[0][0] + 8:] = False
    fg, bg = view_evidence(model, front_pose()[None], CAMERA.K, CAMERA.width, CAMERA.height, seed[None],
                           ~ligament[None])
    evidence = Evidence(fg, bg, np.zeros(len(model), bool), np.zeros(len(model), bool))
    before = segment(model, evidence, visible, graph=graph, settings=settings)
    assert before[part == 0].mean() > 0.85
    uv, _ = project_points(CAMERA.K, invert_pose(front_pose()), np.array([[1.75, -0.3, 4.7]]))
    clicked = click_gaussians(model, front_pose(), CAMERA.K, CAMERA.width, CAMERA.height, uv)
    assert (part[clicked] == 2).all()
    evidence.hard_fg[clicked] = True
    after = segment(model, evidence, visible, graph=graph, settings=settings)
    assert after[clicked].all()
    assert not (before & ~after).any(), f"the click took out {int((before & ~after).sum())} of {int(before.sum())}"
