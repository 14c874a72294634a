"""Annotation around the 3D label: boundary F against a hand count, edge refinement,
occlusion in the exported masks, the scripted phantom motions and the CLI's edit flags."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from helpers.label_images import disc_image

SCRIPTS = Path(__file__).resolve().parents[1] / "benchmarks"


def test_boundary_f_against_a_hand_count():
    from arthrosplat.evaluate.annotation import boundary, boundary_f

    gt = np.zeros((30, 30), bool)
    gt[5:15, 5:15] = True
    pred = np.zeros_like(gt)
    pred[5:15, 8:18] = True                     # the same square 3 px to the right
    assert boundary(gt).sum() == 36
    # Hand count: of the prediction's 36 boundary pixels, its top and bottom rows have 9 of 10
    # within 2 px of the GT's boundary (cols 8..16), its left column 4 of 8 inner pixels (rows
    # 6, 7, 12, 13: the GT's top or bottom row is ≤ 2 away, its left column 3), its right column
    # none (3 px from the GT's right column). 22 / 36 both ways by symmetry.
    assert boundary_f(pred, gt) == pytest.approx(22 / 36)
    assert boundary_f(gt, gt) == 1.0
    assert boundary_f(pred, gt, tolerance_px=3.0) == 1.0
    assert boundary_f(np.zeros_like(gt), gt) == 0.0
    assert np.isnan(boundary_f(np.zeros_like(gt), np.zeros_like(gt)))


def test_summarise_reports_boundary_f():
    from arthrosplat.evaluate.annotation import boundary_f, evaluate_masks, summarise

    gt = np.zeros((30, 30), bool)
    gt[5:15, 5:15] = True
    shifted = np.roll(gt, 3, axis=1)
    masks = {0: gt, 1: gt}
    pred = {0: gt, 1: shifted}
    out = summarise(evaluate_masks(pred, masks, 1), "x", evaluate_masks(pred, masks, 1, boundary_f))
    assert out["x_boundary_f"] == pytest.approx((1 + 22 / 36) / 2)


def test_correction_click_goes_deepest_into_the_thickest_error():
    from arthrosplat.evaluate.annotation import correction_click

    gt = np.zeros((40, 40), bool)
    gt[5:25, 5:25] = True
    pred = gt.copy()
    pred[5:25, 25:32] = True                    # a 7 px wide spill to the right
    pred[5:8, 5:25] = False                     # and a 3 px strip missed at the top
    u, v, add = correction_click(pred, gt)
    # the spill is thicker: remove, on its middle column (28), 4 px from its ends (rows 8–21)
    assert not add and u == 28.5 and 8 < v < 22
    assert correction_click(gt, gt) is None
    # a region touching the image border is measured to the border: the middle of a 6 px strip
    missed = np.zeros_like(gt)
    missed[:, :6] = True
    u, v, add = correction_click(np.zeros_like(gt), missed)
    assert add and u in (2.5, 3.5)
    with pytest.raises(Exception, match="differ in size"):
        correction_click(gt[:10], gt)


def test_the_click_goes_to_the_worst_frame_that_a_click_can_fix():
    from arthrosplat.evaluate.annotation import iou, worst_frame_click

    gt = np.zeros((40, 40), bool)
    gt[10:14, 10:30] = True                     # frame 0: a thin structure, 2 rows missed (IoU 0.5)
    thin = gt.copy()
    thin[12:14] = False
    big = np.zeros_like(gt)
    big[5:35, 5:35] = True                      # frame 1: a 10 px wide strip of it missed (IoU 0.67)
    missed = big.copy()
    missed[5:35, 25:35] = False
    predicted, gt_masks = {0: thin, 1: missed}, {0: gt, 1: big}
    scores = {f: iou(predicted[f], gt_masks[f]) for f in predicted}
    assert scores[0] < scores[1]
    frame, u, v, add = worst_frame_click(predicted, gt_masks, scores)
    assert frame == 1 and add and 25 < u < 35
    assert worst_frame_click({0: gt}, {0: gt}, {0: 1.0}) is None
    # a frame that is right (IoU ≥ 0.85) gets no click, however thick its error
    assert worst_frame_click(predicted, gt_masks, scores, wrong_below=0.6) is None


def test_refine_edges_snaps_a_ragged_projection_to_the_frame():
    from arthrosplat.ar.annotate import refine_edges
    from arthrosplat.evaluate.annotation import boundary_f, iou

    image, truth = disc_image()
    rng = np.random.default_rng(1)
    # The projected label: the disc 1.5 px too wide with a ragged rim (straddling Gaussians).
    u, v = np.meshgrid(np.arange(64) + 0.5, np.arange(64) + 0.5)
    radius = 13.5 + rng.uniform(-1.5, 1.5, size=(64, 64))
    coverage = ((u - 32) ** 2 + (v - 32) ** 2 <= radius**2).astype(np.float32)
    before = coverage >= 0.5
    after = refine_edges(image, coverage, band_px=3)
    assert boundary_f(before, truth, 1.0) < 0.6
    assert boundary_f(after, truth, 1.0) > 0.95 and iou(after, truth) > 0.95


def test_scripted_motions_aim_at_the_acl():
    from arthrosplat.geometry import invert_pose
    from arthrosplat.phantom.anatomy import ACL
    from arthrosplat.phantom.motion import plan_trajectory

    centre = 0.5 * (ACL[0] + ACL[1])
    approach = plan_trajectory("approach", 40, 5.0, 0)
    distance = np.linalg.norm(approach.tips - centre, axis=1)
    assert distance[-1] < 0.75 * distance[0]                  # the scope closes in
    assert np.all(np.diff(distance) < 0.3)                     # steadily
    cam = np.einsum("nij,j->ni", invert_pose(approach.T_world_cam)[:, :3, :3], centre) \
        + invert_pose(approach.T_world_cam)[:, :3, 3]
    off_axis = np.degrees(np.arccos(cam[:, 2] / np.linalg.norm(cam, axis=1)))
    assert off_axis.max() < 10.0                               # the ACL stays near the centre
    orbit = plan_trajectory("orbit", 40, 5.0, 0)
    sight = centre - orbit.tips
    sight /= np.linalg.norm(sight, axis=1, keepdims=True)
    spread = np.degrees(np.arccos(np.clip(sight @ sight.T, -1, 1))).max()
    assert spread > 25.0                                       # seen from clearly different sides
    cam = np.einsum("nij,nj->ni", invert_pose(orbit.T_world_cam)[:, :3, :3], np.broadcast_to(centre, (40, 3))) \
        + invert_pose(orbit.T_world_cam)[:, :3, 3]
    off_axis = np.degrees(np.arccos(cam[:, 2] / np.linalg.norm(cam, axis=1)))
    # Comes onto the ACL from elsewhere, looks away past halfway and comes back.
    assert off_axis[0] > 40.0 and off_axis[10:16].max() < 10.0 and off_axis[22] > 40.0 and off_axis[-1] < 10.0


@pytest.mark.parametrize("motion", ["approach", "orbit"])
def test_scripted_motions_move_as_a_hand_can(motion):
    """At 25 fps no frame turns the view by more than 10° or moves the tip by more than 1 mm (the
    orbit's aim once flipped between solutions and jumped 160° and 15 mm in one frame)."""
    from arthrosplat.phantom.motion import plan_trajectory

    T = plan_trajectory(motion, 200, 25.0, 5).T_world_cam
    relative = np.einsum("nji,njk->nik", T[:-1, :3, :3], T[1:, :3, :3])
    turn = np.degrees(np.arccos(np.clip((np.trace(relative, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    step = np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1)
    assert turn.max() < 10.0 and step.max() < 1.0


def test_occluder_in_front_hides_the_label(tmp_path):
    """A plate in front of half the ligament: the exported masks never cover the plate, and
    visibility.json counts the hidden pixels."""
    from arthrosplat.ar.annotate import label_masks
    from arthrosplat.ar.model import GaussianModel
    from arthrosplat.ar.session import ArRun
    from arthrosplat.io import read_image

    from helpers.segment_scenes import SEGMENT_CAMERA as CAMERA
    from helpers.segment_scenes import ligament_scene, scene_run, surfels

    model, part = ligament_scene()
    xs, ys = np.meshgrid(np.arange(-1.6, 0.0, 0.05), np.arange(-1.0, 0.6, 0.05))
    plate = surfels(np.stack([xs.ravel(), ys.ravel(), np.full(xs.size, 3.6)], 1),
                    np.tile([0.0, 0.0, -1.0], (xs.size, 1)), (0.2, 0.8, 0.3), 0.05)
    arrays = {k: np.concatenate([getattr(model, k).numpy(), plate[k]]) for k in ("means", "quats", "scales")}
    occluded = GaussianModel.from_arrays(arrays["means"], arrays["quats"], arrays["scales"],
                                         np.concatenate([model.opacities.numpy(), plate["opacities"]]),
                                         np.concatenate([model.rgb(), plate["rgb"]]))
    part = np.concatenate([part, np.full(len(plate["means"]), 9)])
    paths = scene_run(tmp_path / "run", occluded)
    session = ArRun(paths)
    indices, poses = session.trajectory
    # Seed on the view from behind (frame 1), where the plate does not hide the ligament.
    seed = label_masks(occluded, np.nonzero(part == 0)[0], poses[1:2], CAMERA.K, CAMERA.width, CAMERA.height)[0]
    view = session.view_constraint(int(indices[1]), session.mask_trimap(seed, int(indices[1])), "seed")
    record = session.segment_label("acl", int(indices[1]), view=view)
    assert not np.isin(record["gaussians"], np.nonzero(part == 9)[0]).any()
    summary = session.export_label("acl", video=False)
    plate_px = label_masks(occluded, np.nonzero(part == 9)[0], poses[:1], CAMERA.K, CAMERA.width, CAMERA.height)[0]
    front = read_image(paths.annotations_dir / "acl" / f"{int(indices[0]):06d}.png", grayscale=True) > 127
    assert plate_px.sum() > 300 and front.sum() > 100
    assert (front & plate_px).sum() == 0, "the label bled onto the occluder"
    rows = json.loads((paths.annotations_dir / "acl" / "visibility.json").read_text())
    assert rows[0]["frame"] == int(indices[0]) and rows[0]["occluded_px"] > 100 and rows[0]["state"] == "visible"
    assert all(0.0 <= r["confidence"] <= 1.0 for r in rows) and "suggested_click_frame" in summary
    assert summary["frames"] == len(indices)


@pytest.mark.slow
def test_cli_annotate_add_remove_end_to_end(tmp_path):
    from arthrosplat.geometry import invert_pose, project_points
    from arthrosplat.io import write_image

    from helpers.ar_runs import run_cli
    from helpers.segment_scenes import SEGMENT_CAMERA as CAMERA
    from helpers.segment_scenes import back_pose, front_pose, ligament_scene, scene_run, truth_masks

    model, part = ligament_scene()
    paths = scene_run(tmp_path / "run", model)

    seed = truth_masks(model, part, [0, 2], front_pose()[None])[0]     # spills onto the block
    write_image(tmp_path / "seed.png", seed.astype(np.uint8) * 255)
    run = str(paths.root)
    code, _, err = run_cli("annotate", run, "--frame", "2", "--remove", "10,10", "--name", "acl")
    assert code == 2 and "no label" in err
    code, out, err = run_cli("-q", "annotate", run, "--frame", "0", "--mask", str(tmp_path / "seed.png"),
                             "--name", "acl", "--no-video")
    assert code == 0, err
    first = json.loads(out)
    assert first["prompts"] == 1 and first["method"] == "mask"
    uv, _ = project_points(CAMERA.K, invert_pose(back_pose()), np.array([[1.75, 0.0, 5.0]]))
    code, out, err = run_cli("-q", "annotate", run, "--frame", "2", "--remove", f"{uv[0, 0]},{uv[0, 1]}",
                             "--name", "acl", "--no-video")
    assert code == 0, err
    second = json.loads(out)
    assert second["method"] == "remove" and second["prompts"] == 1 and second["hard_bg"] > 0
    labels = json.loads((paths.ar_dir / "labels.json").read_text())
    ids = np.array(labels[0]["gaussians"])
    assert np.isin(np.nonzero(part == 2)[0], ids).mean() < 0.05
    assert np.isin(np.nonzero(part == 0)[0], ids).mean() > 0.95
    # An --add click back on the block puts it back; --replace starts afresh from one prompt.
    code, out, err = run_cli("-q", "annotate", run, "--frame", "2", "--add", f"{uv[0, 0]},{uv[0, 1]}",
                             "--name", "acl", "--no-video")
    assert code == 0, err
    labels = json.loads((paths.ar_dir / "labels.json").read_text())
    assert np.isin(np.nonzero(part == 2)[0], labels[0]["gaussians"]).mean() > 0.5
    code, out, err = run_cli("-q", "annotate", run, "--frame", "0", "--mask", str(tmp_path / "seed.png"),
                             "--name", "acl", "--replace", "--no-refine-edges", "--no-video")
    assert code == 0, err
    assert json.loads(out)["prompts"] == 1
    assert len(list((paths.annotations_dir / "acl").glob("0*.png"))) == 8          # every registered frame


def test_evaluation_gives_one_click_on_the_worst_frame_and_scores_again(tmp_path):
    """A tool that spills onto a neighbour in frame 2 gets one remove click there, inside the spill;
    its corrected masks are scored on every frame (the seed frame excepted)."""
    from arthrosplat.evaluate.annotation import evaluate_annotation
    from arthrosplat.evaluate.config import EvaluateConfig
    from arthrosplat.evaluate.ground_truth import GroundTruth
    from arthrosplat.io import write_image

    (tmp_path / "labels").mkdir()
    truth = np.zeros((40, 48), bool)
    truth[10:30, 10:26] = True
    for frame in range(4):
        write_image(tmp_path / "labels" / f"{frame:06d}.png", np.where(truth, 7, 4).astype(np.uint8))
    gt = GroundTruth(tmp_path, None, {0: "none", 4: "tibial_plateau", 7: "acl"}, None, {}, None, None)
    spill = truth.copy()
    spill[10:30, 26:40] = True
    seen: list = []

    def annotate(seed, mask):
        return {0: truth, 1: truth, 2: spill, 3: truth}

    def correct(seed, mask, clicks):
        seen.extend(clicks)
        return {0: truth, 1: truth, 2: truth, 3: truth}

    notes: list[str] = []
    conf = EvaluateConfig(gt_dir=str(tmp_path), min_structure_pixels=10, skip=("baseline",))
    out = evaluate_annotation(annotate, gt, [0, 1, 2, 3], [0, 1, 2, 3], conf, tmp_path, notes, correct=correct)
    assert out["annotation_seed_frame"] == 0 and out["annotation_frames"] == 3
    assert out["annotation_miou"] == pytest.approx((1 + 1 + 320 / 600) / 3)
    [(frame, u, v, add)] = seen
    assert frame == 2 and not add and 26 <= u <= 40 and 10 <= v <= 30
    assert out["annotation_click_frame"] == 2 and out["annotation_click_add"] == 0
    assert out["annotation_click_miou"] == 1.0 and out["annotation_click_frames"] == 3
    # --seed-pixels: a seed must show that much of the structure; here no frame does
    larger = EvaluateConfig(gt_dir=str(tmp_path), min_structure_pixels=10, seed_pixels=321, skip=("baseline",))
    assert evaluate_annotation(annotate, gt, [0, 1, 2, 3], [0, 1, 2, 3], larger, tmp_path, notes) == {}
    assert notes[-1] == "annotation: acl covers ≥ 321 px in no registered frame"


@pytest.mark.slow
def test_orbit_phantom_label_from_a_sliver_covers_the_acl_from_every_side(tmp_path):
    """The phantom's orbit (the ACL comes into view at the edge, is seen from either side, leaves and
    returns) on an ideal model of its GT surface: from the first sliver of the ACL the 3D label is
    the whole ACL in every later frame, also after it came back, and stops at the PCL it touches."""
    import importlib.util

    from arthrosplat.ar.session import ArRun
    from arthrosplat.evaluate.annotation import first_visible, iou
    from arthrosplat.io import read_image
    from arthrosplat.phantom import PhantomConfig, generate_or_reuse
    from arthrosplat.run import RunPaths

    spec = importlib.util.spec_from_file_location("annotation_bench", SCRIPTS / "annotation.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    phantom = tmp_path / "phantom"
    generate_or_reuse(phantom, PhantomConfig(frames=30, width=160, height=128, fps=30 / 8.0, motion="orbit", seed=0))
    bench.ideal_run(phantom, tmp_path / "run", 30000)
    session = ArRun(RunPaths(tmp_path / "run"))
    labels = {f: read_image(phantom / "gt" / "labels" / f"{f:06d}.png", grayscale=True)
              for f in map(int, session.trajectory[0])}
    acl = {f: lab == 7 for f, lab in labels.items()}
    seed = first_visible(acl, 50)
    assert acl[seed].sum() < 0.1 * max(m.sum() for m in acl.values()), "the seed should be a sliver"
    masks = session.annotate_mask(seed, acl[seed])
    scores = {f: iou(masks[f], acl[f]) for f in acl if f != seed and acl[f].sum() >= 50}
    returned = [f for f in scores if f >= 20]                  # after the view rolled away and back
    assert len(returned) >= 5 and min(scores[f] for f in returned) > 0.8
    assert np.mean(list(scores.values())) > 0.85
    pcl = sum(int((masks[f] & (labels[f] == 8)).sum()) for f in scores)
    assert pcl < 0.02 * sum(int(m.sum()) for m in masks.values()), "the label spilled onto the PCL"


@pytest.mark.slow
def test_similar_colours_orbit_one_sided_seed_keeps_precision_and_empty_frames_stay_empty(tmp_path):
    """Issue 25: on the orbit with ``--tissue-colours similar`` (ligaments, synovium and fat pad a few
    ΔE apart) and an ideal model of its GT surface, the label from the first sliver of the ACL (seen
    from one side) keeps pixel precision ≥ 0.85 and recall ≥ 0.85 summed over the frames, and a frame
    that does not show the ACL gets an empty mask."""
    import importlib.util

    from arthrosplat.ar.session import ArRun
    from arthrosplat.evaluate.annotation import first_visible, pixel_scores
    from arthrosplat.io import read_image
    from arthrosplat.phantom import PhantomConfig, generate_or_reuse
    from arthrosplat.run import RunPaths

    spec = importlib.util.spec_from_file_location("annotation_bench", SCRIPTS / "annotation.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    phantom = tmp_path / "phantom"
    generate_or_reuse(phantom, PhantomConfig(frames=30, width=160, height=128, fps=30 / 8.0, motion="orbit", seed=0,
                                             tissue_colours="similar"))
    bench.ideal_run(phantom, tmp_path / "run", 30000)
    session = ArRun(RunPaths(tmp_path / "run"))
    acl = {f: read_image(phantom / "gt" / "labels" / f"{f:06d}.png", grayscale=True) == 7
           for f in map(int, session.trajectory[0])}
    seed = first_visible(acl, 50)
    masks = session.annotate_mask(seed, acl[seed])
    scores = pixel_scores(masks, {f: m for f, m in acl.items() if f != seed}, "x", session.fov_mask)
    assert scores["x_precision"] >= 0.85 and scores["x_recall"] >= 0.85, scores
    empty = [f for f, m in acl.items() if not m.any()]
    assert empty, "the orbit should look away from the ACL in some frame"
    assert all(not masks[f].any() for f in empty), {f: int(masks[f].sum()) for f in empty}
