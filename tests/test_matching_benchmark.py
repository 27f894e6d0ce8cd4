"""The benchmarks' ground truth and statistics: scenes (rendering is exercised by the script), zoomed
scenes, real image pairs."""

import gc
import json
import os
import subprocess
import sys
import weakref
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from pictures import is_figure, read_png

from pipeline.matching_benchmark import (MISS_CAUSES, Frames, hits_of, render_frames, run_method, subsets,
                                         target_component, zoom_frames)
from pipeline.perception import PRESETS, MatcherConfig, make_matcher
from pipeline.perception.hierarchical import LOOK_ALIKES, PART_VERIFICATIONS
from pipeline.perception.real_pairs import ImagePair, box_iou, load_pairs, run_on_pairs, score_matches
from pipeline.stats import wilson_interval
from tasks.visual_servo import TEMPLATE_BOX

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "scripts"))
from benchmark_matching import slow_on_pairs_note  # noqa: E402


def test_wilson_interval_known_values():
    assert wilson_interval(0, 10) == pytest.approx((0.0, 0.2775), abs=1e-4)
    assert wilson_interval(45, 50) == pytest.approx((0.7864, 0.9565), abs=1e-4)
    assert wilson_interval(0, 0) == (0.0, 1.0)
    for n in range(1, 60):  # the interval holds the rate even where rounding would put it a hair outside
        assert all(wilson_interval(k, n)[0] <= k / n <= wilson_interval(k, n)[1] for k in range(n + 1))


def test_target_component_is_the_largest_piece_of_the_target():
    segmentation = np.zeros((20, 20), np.int16)
    segmentation[2:4, 2:4] = 7  # a 4 px sliver
    segmentation[10:15, 10:16] = 7  # the 30 px body
    segmentation[0:5, 15:20] = 3  # another object
    mask = target_component(segmentation, 7)
    assert mask.sum() == 30 and mask[12, 12] and not mask[2, 2]


def test_hits_need_a_finite_point_inside_the_mask():
    mask = np.zeros((1, 8, 8), bool)
    mask[0, 2:5, 3:6] = True  # rows 2-4, cols 3-5: x in [3, 6), y in [2, 5)
    frames = Frames(*(np.zeros(1),) * 3, np.repeat(mask, 4, 0), *(np.zeros(1),) * 4)
    predictions = np.array([[3.0, 2.0, 1], [5.99, 4.99, 1], [6.0, 3.0, 1], [np.nan, np.nan, 0]])
    assert hits_of(predictions, frames).tolist() == [True, True, False, False]


def test_the_breakdown_splits_frames_by_the_target_s_visible_area():
    n = 8
    masks = np.zeros((n, 16, 16), bool)
    for i in range(n):
        masks[i, :i + 1, :i + 1] = True  # areas 1, 4, ..., 64 px^2
    rng = np.random.default_rng(0)
    frames = Frames(np.arange(n), np.zeros((n, 16, 16, 3), np.uint8), np.zeros((n, 4, 4, 3), np.uint8), masks,
                    np.zeros((n, 2)), rng.uniform(size=(n, 4)), np.zeros((n, 2), int), rng.uniform(size=(n, 2, 3)))
    parts = subsets(frames)
    assert parts["target_area_lowest_quartile"].tolist() == [True, True, False, False, False, False, False, False]
    assert parts["target_area_highest_quartile"].tolist() == [False] * 6 + [True, True]


# ---------------------------------------------------------------- zoomed frames
def test_zoom_moves_the_mask_and_its_centroid_together():
    mask = np.zeros((1, 64, 64), bool)
    mask[0, 10:20, 40:50] = True
    image = np.repeat(mask[..., None], 3, -1).astype(np.uint8) * 255
    frames = Frames(np.zeros(1), image, np.zeros((1, 32, 32, 3), np.uint8), mask, np.array([[45.0, 15.0]]),
                    *(np.zeros(1),) * 3)
    zoomed, factors = zoom_frames(frames, 1.3, 1.3)
    assert factors.tolist() == [1.3]
    rows, cols = np.nonzero(zoomed.target_masks[0])
    np.testing.assert_allclose(zoomed.centroids[0], [cols.mean() + 0.5, rows.mean() + 0.5], atol=0.6)
    np.testing.assert_allclose(zoomed.centroids[0], (np.array([45.0, 15.0]) - 32) * 1.3 + 32)
    assert abs(zoomed.target_masks[0].sum() / mask.sum() - 1.3 ** 2) < 0.15
    assert (zoomed.images[0, ..., 0] > 127).sum() == pytest.approx(zoomed.target_masks[0].sum(), rel=0.1)


# ---------------------------------------------------------------- real image pairs
def write_pair(folder, number, frames, boxes, size=(40, 60)):
    """Write pair ``number``'s two frames (label frm1/frm2, frame number) with boxes; images are noise."""
    rng = np.random.default_rng(number)
    for (label, frame), box in zip(frames, boxes):
        stem = folder / f"pair{number:04d}_frm{label}_Seq_{frame:04d}"
        cv2.imwrite(str(stem.with_suffix(".jpg")), rng.integers(0, 255, (*size, 3), dtype=np.uint8))
        stem.with_suffix(".txt").write_text(",".join(str(v) for v in box) + "\n")


def test_pairs_load_in_order_and_mislabelled_frames_keep_time_order(tmp_path):
    write_pair(tmp_path, 2, [(1, 5), (2, 35)], [(1.5, 2.25, 10, 12), (3, 4, 10, 12)])
    write_pair(tmp_path, 1, [(1, 80), (1, 50)], [(5, 5, 8, 9), (6, 6, 8, 9)])  # both called frm1: frame 50 first
    pairs = load_pairs(tmp_path)
    assert [p.name for p in pairs] == ["pair0001", "pair0002"]
    assert pairs[0].template_box.tolist() == [6, 6, 8, 9] and pairs[0].true_box.tolist() == [5, 5, 8, 9]
    assert pairs[1].template().shape == (12, 10, 3)  # rows round(2.25)..round(14.25), cols round(1.5)..round(11.5)
    assert pairs[1].search_image.shape == (40, 60, 3)
    context = pairs[1].template_context()  # the template's picture and where it was cut, for prepare_in_context
    assert context.boxes.tolist() == [[2.0, 2.0, 10.0, 12.0]] and np.array_equal(context.images[0], pairs[1].template_image)
    assert np.array_equal(pairs[1].template_image[2:14, 2:12], pairs[1].template())


@pytest.mark.parametrize("problem, words", [("missing box", "is missing"), ("bad box", "x,y,w,h"),
                                            ("one frame", "expected 2"), ("empty", "no pairNNNN")])
def test_bad_pair_folders_say_what_is_wrong(tmp_path, problem, words):
    if problem != "empty":
        write_pair(tmp_path, 1, [(1, 1), (2, 31)], [(1, 1, 5, 5), (2, 2, 5, 5)])
    if problem == "missing box":
        (tmp_path / "pair0001_frm2_Seq_0031.txt").unlink()
    elif problem == "bad box":
        (tmp_path / "pair0001_frm2_Seq_0031.txt").write_text("1,2,3\n")
    elif problem == "one frame":
        (tmp_path / "pair0001_frm2_Seq_0031.jpg").unlink()
    with pytest.raises((ValueError, FileNotFoundError), match=words):
        load_pairs(tmp_path)
    with pytest.raises(FileNotFoundError, match="not a folder"):
        load_pairs(tmp_path / "nowhere")


def test_each_pair_s_prepared_template_is_freed_before_the_next_is_made(tmp_path):
    """KTM's smallest templates are enlarged 5x with their images, and their spectra took about 9 GB: two
    pairs' prepared templates alive at once took the pair benchmark's peak from 12 to 16 GB (KTM pairs 116-118)."""
    for number in (1, 2, 3):
        write_pair(tmp_path, number, [(1, 1), (2, 2)], [(10, 8, 16, 12), (14, 10, 16, 12)])

    class Held:  # weakref-able, as the hncc matchers' PreparedTemplates are
        def __init__(self, value):
            self.value = value

    class Watched(type(make_matcher("pixel_ncc"))):
        """pixel NCC that records, at each prepare, whether the previous pair's prepared template still lives."""
        earlier, alive = None, []

        def prepare(self, templates):
            self.alive.append(self.earlier is not None and self.earlier() is not None)
            prepared = Held(super().prepare(templates))
            self.earlier = weakref.ref(prepared)
            return prepared

        def template_shape(self, prepared):
            return super().template_shape(prepared.value)

        def match_prepared(self, images, prepared):
            return super().match_prepared(images, prepared.value)

    gc.disable()  # only reference counting may free them, as in a run
    try:
        result = run_on_pairs(Watched(), load_pairs(tmp_path))
    finally:
        gc.enable()
    assert Watched.alive == [False, False, False] and len(result["iou"]) == 3


def test_iou_and_success_auc():
    boxes = np.array([[10.0, 10, 20, 10]] * 3)
    centres = np.array([[20.0, 15], [30.0, 15], [np.nan, np.nan]])  # exact, half a width off (on the edge), lost
    iou = box_iou(centres, np.array([[20.0, 10]] * 3), boxes)
    np.testing.assert_allclose(iou, [1.0, 1 / 3, 0.0])
    pairs = [ImagePair("p", np.zeros((1, 1, 3), np.uint8), b, np.zeros((1, 1, 3), np.uint8), b) for b in boxes]
    result = score_matches(centres, pairs)
    # IoU 1 beats every threshold below 1 (20 of 21), IoU 1/3 those up to 0.3 (7 of 21), lost none
    assert result["auc"] == pytest.approx((20 + 7) / 21 / 3)
    assert result["hit_rate"] == pytest.approx(1 / 3)  # boxes are half-open: x = 30 lies outside [10, 30)


def test_the_benchmark_s_last_line_carries_the_host_and_the_ratio_to_pixel_ncc(tmp_path):
    """Times from a shared host are only comparable within a run: the JSON line says how loaded the
    host was and gives each method's median over pixel NCC's."""
    pairs = tmp_path / "pairs"
    pairs.mkdir()
    for number in (1, 2):
        write_pair(pairs, number, [(1, 1), (2, 2)], [(10, 8, 16, 12), (14, 10, 16, 12)])
    script = REPO / "scripts" / "benchmark_matching.py"
    run = subprocess.Popen([sys.executable, str(script), "--pairs", str(pairs), "--methods", "pixel_ncc", "orb",
                            "--threads", "1", "--out", str(tmp_path / "out")], stdout=subprocess.PIPE,
                           stderr=subprocess.DEVNULL, text=True)
    printed = run.stdout.read()
    _, status, usage = os.wait4(run.pid, 0)  # this child's own resource use, as the kernel counted it
    assert os.waitstatus_to_exitcode(status) == 0
    last = json.loads(printed.strip().splitlines()[-1])
    assert set(last["host"]) == {"omp_wait_policy", "threads", "load_1min_start", "load_1min_end", "peak_rss_gb"}
    assert last["host"]["omp_wait_policy"] == "PASSIVE" and last["host"]["threads"] == 1
    # the peak resident memory it reports is the kernel's (ru_maxrss, kB) in GB, not in kB or bytes: at most
    # the peak of the whole process (which may still grow after the line is printed), and most of it
    kernel_gb = usage.ru_maxrss / 1e6
    assert 0.5 * kernel_gb <= last["host"]["peak_rss_gb"] <= kernel_gb + 0.01
    ratio = last["methods"]["orb"]["ms_per_match"] / last["methods"]["pixel_ncc"]["ms_per_match"]
    assert last["methods"]["orb"]["ms_vs_pixel_ncc"] == pytest.approx(ratio, abs=0.01)
    saved = json.loads((tmp_path / "out" / "results.json").read_text())["methods"]
    for name in ("pixel_ncc", "orb"):  # the printed times are the saved ones, rounded
        assert last["methods"][name]["ms_per_match"] == round(saved[name]["ms_per_match"], 2)


def test_frames_keep_the_goal_images_that_context_matchers_need(tmp_path):
    """Rendered frames keep each template's picture; frames saved before that load without it, and a
    matcher that uses it (``uses_context``) then says to render them again."""
    frames, _ = render_frames(2, 4, variant="realistic")
    x, y, w, h = TEMPLATE_BOX
    assert np.array_equal(frames.goal_images[:, y:y + h, x:x + w], frames.templates)
    contexts = frames.template_contexts(slice(1, 2))
    assert contexts.images.shape == (1, 256, 256, 3) and contexts.boxes.tolist() == [list(map(float, TEMPLATE_BOX))]
    frames.save(tmp_path / "new.npz")
    assert np.array_equal(Frames.load(tmp_path / "new.npz").goal_images, frames.goal_images)
    old = Frames(**{**vars(frames), "goal_images": None})
    old.save(tmp_path / "old.npz")
    assert "goal_images" not in np.load(tmp_path / "old.npz").files and Frames.load(tmp_path / "old.npz").goal_images is None
    matcher = make_matcher("robust")
    with pytest.raises(ValueError, match="delete the frames file and run again"):
        run_method(matcher, Frames.load(tmp_path / "old.npz"))
    result = run_method(matcher, frames)
    assert result["predictions"].shape == (2, 3) and result["stood"] is None
    cascade = make_matcher("robust_cascade")
    stood = run_method(cascade, frames)["stood"]
    explained = [cascade.explain(torch.from_numpy(frames.images[i])[None], frames.prepared_templates(cascade, slice(i, i + 1)))
                 for i in range(2)]
    assert stood.dtype == bool and stood.tolist() == [e.escalated is False for e in explained]
    script = REPO / "scripts" / "benchmark_matching.py"
    done = subprocess.run([sys.executable, str(script), "--variant", "realistic", "--scenes", "2", "--frames",
                           str(tmp_path / "old.npz"), "--methods", "pixel_ncc", "photo",
                           "--out", str(tmp_path / "out")], capture_output=True, text=True)
    assert done.returncode != 0 and "Traceback" not in done.stderr  # refused before any method runs, in one line
    assert "photo need each template's goal image" in done.stderr
    assert not (tmp_path / "out" / "results.json").exists()
    subprocess.run([sys.executable, str(script), "--variant", "realistic", "--scenes", "2", "--frames",
                    str(tmp_path / "new.npz"), "--methods", "pixel_ncc", "paper", "photo",
                    cascade.name, "--examples", "2", "--threads", "1", "--out", str(tmp_path / "out")], capture_output=True, text=True,
                   check=True)
    written = {path.name for path in (tmp_path / "out").iterdir()}
    assert {"results.json", "examples.png", "explained_photo.png", "explained_paper.png"} <= written
    assert not any(name.startswith("explained_pixel") for name in written)  # only the CNN matchers explain
    methods = json.loads((tmp_path / "out" / "results.json").read_text())["methods"]
    assert "miss_causes" not in methods["pixel_ncc"]
    assert set(methods) == {"pixel_ncc", "paper", "photo", cascade.name}  # results are keyed by the preset names
    for name in methods:  # each records the configuration that ran, which rebuilds the preset
        assert MatcherConfig.from_record(methods[name]["config"]) == PRESETS[name]
    for name in ("paper", "photo"):  # every miss has its one cause
        causes = methods[name]["miss_causes"]
        assert sum(causes[c] for c in MISS_CAUSES) == round(2 * (1 - methods[name]["match_rate"]))
    assert "stood_share" not in methods["photo"]
    split = methods[cascade.name]
    assert split["stood"]["n"] == int(stood.sum()) and split["stood"]["n"] + split["escalated"]["n"] == 2
    assert split["stood_share"] == stood.mean()
    assert f"{cascade.name}: the whole template's pass decided {int(stood.sum())} frames" in \
        (tmp_path / "out" / "table.md").read_text()


def test_a_scale_searching_verified_fused_matcher_is_announced_as_slow_before_real_pairs():
    """KTM's photographs take such a matcher seconds per pair: the script says so and names the faster setting."""
    look_alikes = PRESETS["scale"].replace(look_alikes=LOOK_ALIKES)  # five scales, verified
    assert "the photo preset (one scale, unverified)" in slow_on_pairs_note(make_matcher(look_alikes))
    halves = PRESETS["scale"].replace(parts="halves", verification=PART_VERIFICATIONS["halves"])
    assert "four halves" in slow_on_pairs_note(make_matcher(halves))
    assert "four halves" in slow_on_pairs_note(make_matcher("robust"))
    assert "four halves" not in slow_on_pairs_note(make_matcher(look_alikes))
    assert slow_on_pairs_note(make_matcher(look_alikes.replace(scales=(1.0,)))) is None
    assert slow_on_pairs_note(make_matcher(PRESETS["scale"].replace(verification=None))) is None
    assert slow_on_pairs_note(make_matcher("photo")) is None  # the faster setting the note names
    assert slow_on_pairs_note(make_matcher("pixel_ncc")) is None


def test_the_pairs_benchmark_explains_each_hierarchical_method_on_its_pairs(tmp_path):
    """With ``--pairs``, a hierarchical method also gets explained_NAME.png (``real_pairs.explained_pairs``):
    here pair 1's search frame is its template frame shifted by (4, 2) px, so the match hits, and pair 2's is
    other noise, a miss; pixel NCC gets no such picture."""
    pairs = tmp_path / "pairs"
    pairs.mkdir()
    rng = np.random.default_rng(0)
    first = rng.integers(0, 255, (64, 80, 3), dtype=np.uint8)
    searched = {1: np.roll(first, (2, 4), axis=(0, 1)), 2: rng.integers(0, 255, (64, 80, 3), dtype=np.uint8)}
    for number, second in searched.items():
        for label, image, box in ((1, first, (20, 16, 32, 32)), (2, second, (24, 18, 32, 32))):
            stem = pairs / f"pair{number:04d}_frm{label}_Seq_{label:04d}"
            cv2.imwrite(str(stem.with_suffix(".jpg")), image[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 100])
            stem.with_suffix(".txt").write_text(",".join(map(str, box)) + "\n")
    script = REPO / "scripts" / "benchmark_matching.py"
    subprocess.run([sys.executable, str(script), "--pairs", str(pairs), "--methods", "pixel_ncc", "scale",
                    "--scales", "1.0", "--no-verify", "--examples", "2", "--threads", "1",
                    "--out", str(tmp_path / "out")], capture_output=True, text=True, check=True)
    iou = json.loads((tmp_path / "out" / "results.json").read_text())["methods"]["scale"]["iou"]
    assert iou[0] > 0.5 >= iou[1]
    explained = read_png(tmp_path / "out" / "explained_scale.png")
    assert is_figure(explained, 7.2, 3.3 * 2, dpi=90)  # the hit and the miss, one row each
    assert not (tmp_path / "out" / "explained_pixel_ncc.png").exists()
    wrong = subprocess.run([sys.executable, str(script), "--pairs", str(pairs), "--methods", "scale",
                            "--tap-weights", "1", "2", "--out", str(tmp_path / "wrong")], capture_output=True, text=True)
    assert wrong.returncode == 1 and "Traceback" not in wrong.stderr
    assert "scale: need one non-negative tap weight per tap (1, 4.conv.0, 7.conv.0), not all 0; got (1.0, 2.0)" \
        in wrong.stderr
