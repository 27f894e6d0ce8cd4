"""Template matchers: NCC against OpenCV, localisation, batching, weights, baselines, errors."""

import copy
import threading

import cv2
import numpy as np
import pytest
import torch
import torchvision
from torch import nn

from pipeline.perception import PRESET_NAMES, PRESETS, DeepNCCMatcher, HierarchicalNCCMatcher, MatcherConfig, make_matcher
from pipeline.perception.backbones import (BACKBONES, FeatureExtractor, MultiTapExtractor, _row_bands, choose_layer,
                                           layer_geometries, tap_geometry)
from pipeline.perception.hierarchical import CASCADE, LOOK_ALIKES, PART_NAMES, PART_VERIFICATIONS, LookAlikes, Verification
from pipeline.perception.ncc import FeatureMapNCC, TemplateSpectra, ncc_map, refined_peak, stacked_maps
from pipeline.perception.threads import map_on_threads
from pipeline.perception.weights import (MOBILENET_V2_FILE, SHA256, CorruptWeightsError, MissingWeightsError,
                                         checkpoint_path, has_expected_hash, seed_mobilenet_v2, sha256)


def textured_scene(seed: int = 0, size: int = 256) -> np.ndarray:
    """(size, size, 3) uint8: grey table with smooth noise and a few saturated shapes."""
    rng = np.random.default_rng(seed)
    noise = cv2.GaussianBlur(rng.normal(0, 1, (size, size)).astype(np.float32), (0, 0), 3)
    image = np.clip(170 + 25 * noise / noise.std(), 0, 255)[..., None].repeat(3, -1).astype(np.uint8)
    for _ in range(12):
        colour = tuple(int(c) for c in rng.integers(30, 255, 3))
        centre = tuple(int(c) for c in rng.integers(15, size - 15, 2))
        if rng.random() < 0.5:
            cv2.circle(image, centre, int(rng.integers(6, 14)), colour, -1, cv2.LINE_AA)
        else:
            half = int(rng.integers(5, 12))
            cv2.rectangle(image, (centre[0] - half, centre[1] - half), (centre[0] + half, centre[1] + half), colour, -1)
    return image


def identity_extractor() -> FeatureExtractor:
    """Features = raw 0-255 pixel values (no normalisation), stride 1."""
    return FeatureExtractor(nn.Identity(), stride=1, receptive_field=1, pixel_mean=(0, 0, 0), pixel_std=(1 / 255,) * 3)


HALVES = PRESETS["scale"].replace(parts="halves", verification=PART_VERIFICATIONS["halves"])
"""The scale preset scoring the template's best half (what ``robust`` is without look-alikes)."""


@pytest.fixture(scope="module")
def cnn() -> DeepNCCMatcher:
    seed_mobilenet_v2()
    return DeepNCCMatcher("mobilenet_v2")


@pytest.fixture(scope="module")
def hncc() -> HierarchicalNCCMatcher:
    seed_mobilenet_v2()
    return make_matcher("scale")


@pytest.fixture(scope="module")
def halves() -> HierarchicalNCCMatcher:
    seed_mobilenet_v2()
    return make_matcher(HALVES)


# ---------------------------------------------------------------- NCC (Eq. 1)
@pytest.mark.parametrize("channels", [1, 3])
def test_identity_backbone_ncc_equals_opencv(channels):
    rng = np.random.default_rng(1)
    grey = cv2.GaussianBlur(rng.uniform(0, 255, (80, 90)).astype(np.float32), (0, 0), 2)
    grey = cv2.normalize(grey, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    image = np.stack([grey, grey, grey], -1) if channels == 1 else textured_scene(2, 96)[:80, :90]
    template = image[20:52, 33:65].copy()
    matcher = DeepNCCMatcher(identity_extractor())
    ours = matcher.ncc_maps(torch.from_numpy(image)[None], matcher.prepare(torch.from_numpy(template)[None]))[0][0]
    reference = cv2.matchTemplate(image[..., 0] if channels == 1 else image,
                                  template[..., 0] if channels == 1 else template, cv2.TM_CCOEFF_NORMED)
    assert ours.shape == reference.shape
    np.testing.assert_allclose(ours.numpy(), reference, atol=1e-4)


def test_identity_backbone_peak_is_the_cut_place():
    image = textured_scene(3)
    x, y, score = DeepNCCMatcher(identity_extractor()).match(image, image[101:133, 57:89].copy())
    assert (x, y) == pytest.approx((57 + 16, 101 + 16), abs=0.05)
    assert score == pytest.approx(1.0, abs=1e-4)


# ---------------------------------------------------------------- CNN matcher
def test_layer_rule_for_32px_templates():
    vgg = torchvision.models.vgg16().features
    chosen = choose_layer(layer_geometries(vgg), 32)
    assert (chosen.depth, chosen.receptive_field, chosen.stride) == (14, 32, 4)  # conv3_2 + ReLU
    assert isinstance(vgg[chosen.depth - 1], nn.ReLU)
    mobilenet = choose_layer(layer_geometries(torchvision.models.mobilenet_v2().features), 32)
    assert (mobilenet.depth, mobilenet.receptive_field, mobilenet.stride) == (4, 19, 4)


@pytest.mark.parametrize("row, col", [(40, 40), (101, 150), (190, 23), (0, 224)])
def test_cnn_finds_a_cut_template_within_a_pixel(cnn, row, col):
    image = textured_scene(4)
    x, y, _ = cnn.match(image, image[row:row + 32, col:col + 32].copy())
    assert abs(x - (col + 16)) < 1 and abs(y - (row + 16)) < 1


def test_batched_equals_unbatched(cnn):
    images = np.stack([textured_scene(s) for s in (5, 6, 7)])
    templates = np.stack([images[0, 10:42, 20:52], images[1, 120:152, 90:122], images[2, 200:232, 180:212]])
    batched = cnn.match_batch(torch.from_numpy(images), torch.from_numpy(templates))
    single = torch.tensor([cnn.match(i, t) for i, t in zip(images, templates)])
    torch.testing.assert_close(batched, single, atol=1e-4, rtol=0)


def test_prepared_template_broadcasts_over_images(cnn):
    """One prepared template, two different images: each gets its own match, the one it gets alone."""
    image = textured_scene(8)
    template = image[60:92, 70:102].copy()
    shifted = np.roll(image, (9, -13), axis=(0, 1))
    result = cnn.match_batch(torch.from_numpy(np.stack([image, shifted])), cnn.prepare(torch.from_numpy(template)[None]))
    assert result.shape == (2, 3)
    for row, alone in zip(result, (cnn.match(image, template), cnn.match(shifted, template))):
        torch.testing.assert_close(row, torch.tensor(alone, dtype=row.dtype), atol=1e-4, rtol=0)
    assert abs(float(result[1, 0] - result[0, 0]) + 13) < 1 and abs(float(result[1, 1] - result[0, 1]) - 9) < 1


@pytest.mark.parametrize("dy, dx", [(0, 7), (5, -3), (-10, 13)])
def test_shifting_the_image_shifts_the_peak(cnn, dy, dx):
    image = textured_scene(9)
    template = image[110:142, 100:132].copy()
    x0, y0, _ = cnn.match(image, template)
    x1, y1, _ = cnn.match(np.roll(image, (dy, dx), axis=(0, 1)), template)
    assert (x1 - x0, y1 - y0) == pytest.approx((dx, dy), abs=0.75)


def test_multi_scale_finds_a_resized_template(cnn):
    image = textured_scene(10)
    template = cv2.resize(image[80:120, 60:100], (32, 32), interpolation=cv2.INTER_AREA)  # object at 0.8x
    matcher = DeepNCCMatcher(cnn.extractor, scales=(1.0, 1.25))
    x, y, _ = matcher.match(image, template)
    assert abs(x - 80) < 2 and abs(y - 100) < 2


# ---------------------------------------------------------------- hierarchical, scale-adaptive matcher
def test_cached_spectrum_ncc_equals_ncc_map():
    generator = torch.Generator().manual_seed(0)
    features = torch.randn(3, 6, 40, 52, generator=generator)
    templates = torch.randn(3, 6, 9, 7, generator=generator)
    maps = FeatureMapNCC(features)
    torch.testing.assert_close(maps.scores(TemplateSpectra(templates))[0], ncc_map(features, templates), atol=1e-5, rtol=0)
    one = maps.scores(TemplateSpectra(templates[:1]))[0]  # one template against every map
    torch.testing.assert_close(one[2], ncc_map(features[2:], templates[:1])[0], atol=1e-5, rtol=0)
    larger = torch.randn(3, 6, 13, 11, generator=generator)  # two sizes in one stack
    both = maps.scores(TemplateSpectra([templates, larger]))
    for scores, kernels in zip(both, (templates, larger)):
        torch.testing.assert_close(scores, ncc_map(features, kernels), atol=1e-5, rtol=0)


@pytest.mark.parametrize("centring", ["window", "image"])
def test_all_pairs_ncc_compares_every_template_with_every_map(centring):
    """``all_pairs`` (the look-alikes against every verification crop at once) equals each template
    scored against each map alone; templates that cannot be paired with the maps are refused."""
    generator = torch.Generator().manual_seed(3)
    features = torch.rand(2, 5, 30, 34, generator=generator)
    templates = [torch.rand(3, 5, 6, 8, generator=generator), torch.rand(3, 5, 9, 7, generator=generator)]
    maps = FeatureMapNCC(features, centring)
    together = maps.scores(TemplateSpectra(templates, centring), all_pairs=True)
    for size, scores in enumerate(together):
        assert scores.shape[0] == 3 * 2
        for t in range(3):
            for b in range(2):
                alone = maps.select(b).scores(TemplateSpectra(templates[size][t:t + 1], centring))[0][0]
                torch.testing.assert_close(scores[t * 2 + b], alone, atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match="cannot be paired"):
        maps.scores(TemplateSpectra(templates, centring))


def test_window_ncc_keeps_small_windows_exact_on_a_large_map():
    """A KTM-sized map (stem grid of a 1280x720 photo) with a bright half: the summed-area tables
    must keep a 5x5 window's sums (float32 tables moved a KTM match by 197 px)."""
    generator = torch.Generator().manual_seed(2)
    features = torch.rand(1, 4, 360, 640, generator=generator) + 30.0 * (torch.arange(640) >= 320)
    template = features[:, :, 300:305, 600:605].clone()
    scores = FeatureMapNCC(features).scores(TemplateSpectra(template))[0][0]
    x, kernel = features.double(), (template - template.mean((2, 3), keepdim=True)).double()
    ones = torch.ones(1, 4, 5, 5, dtype=torch.float64)
    energy = torch.nn.functional.conv2d(x.square(), ones)[0, 0] - torch.nn.functional.conv2d(
        x, torch.ones(4, 1, 5, 5, dtype=torch.float64), groups=4)[0].square().sum(0) / 25
    expected = torch.nn.functional.conv2d(x, kernel)[0, 0] / torch.sqrt(energy * kernel.square().sum())
    torch.testing.assert_close(scores.double(), expected, atol=1e-3, rtol=0)
    assert scores.flatten().argmax() == 300 * scores.shape[1] + 600


def test_image_centred_ncc_is_the_cosine_after_removing_the_maps_channel_means():
    generator = torch.Generator().manual_seed(1)
    features = torch.rand(2, 5, 30, 34, generator=generator)
    template = torch.rand(1, 5, 6, 8, generator=generator)
    scores = FeatureMapNCC(features, "image").scores(TemplateSpectra(template, "image"))[0]
    for b in range(2):
        mean = features[b:b + 1].mean((2, 3), keepdim=True)
        window, kernel = features[b:b + 1] - mean, template - mean
        numerator = torch.nn.functional.conv2d(window, kernel)[0, 0]
        energy = torch.nn.functional.conv2d(window.square().sum(1, keepdim=True), torch.ones(1, 1, 6, 8))[0, 0]
        torch.testing.assert_close(scores[b], numerator / torch.sqrt(energy * kernel.square().sum()), atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match="centring"):
        FeatureMapNCC(features, "window").scores(TemplateSpectra(template, "image"))


def test_tap_geometry_and_shapes():
    features = torchvision.models.mobilenet_v2().features
    assert [(t.receptive_field, t.stride) for t in (tap_geometry(features, m) for m in ("0", "4.conv.0", "7.conv.0"))] \
        == [(3, 2), (19, 4), (59, 8)]
    block, last_layer = tap_geometry(features, "3"), tap_geometry(features, "3.conv.3")  # a block ends with its last layer
    assert (block.receptive_field, block.stride) == (last_layer.receptive_field, last_layer.stride)
    with pytest.raises(ValueError, match="no module"):
        tap_geometry(features, "4.conv.9")
    extractor = MultiTapExtractor(features, ("7.conv.0", "0"), (0.5,) * 3, (0.25,) * 3)
    maps = extractor(torch.zeros(2, 45, 70, 3, dtype=torch.uint8))
    assert [tuple(m.shape) for m in maps] == [(2, 192, 6, 9), (2, 32, 23, 35)]  # ceil(H / stride) cells


def test_a_subset_of_taps_gives_the_full_pass_maps(cnn):
    """Stopping after the deepest wanted tap, with only the context it needs, changes no cell."""
    extractor = MultiTapExtractor.from_torchvision("mobilenet_v2", ("0", "4.conv.0", "7.conv.0"))
    image = torch.from_numpy(textured_scene(3, 64))[None]
    with torch.inference_mode():
        full = extractor(image)
        subset = extractor(image, (1, 0))
    for got, want in zip(subset, (full[1], full[0])):
        assert want.abs().mean() > 0.1  # live features, not a dead random network
        torch.testing.assert_close(got, want, atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize("shape", [(1, 256, 256, 3), (1, 203, 118, 3), (3, 64, 80, 3), (1, 30, 40, 3)])
def test_the_pass_shared_out_between_threads_gives_the_same_maps(cnn, shape):
    """Two threads split a batch by images and one image by bands of rows (``_row_bands``; a template-sized
    image stays whole): every tap's map is the one-thread pass's, to the bit, in its layout, and the
    ``planar`` maps too, contiguous."""
    extractor = MultiTapExtractor.from_torchvision("mobilenet_v2", ("1", "4.conv.0", "7.conv.0"))
    image = torch.from_numpy(np.stack([textured_scene(20 + b, 256)[:shape[1], :shape[2]] for b in range(shape[0])]))
    threads = torch.get_num_threads()
    try:
        with torch.inference_mode():
            torch.set_num_threads(1)
            one = extractor(image)
            torch.set_num_threads(2)
            two, planar = extractor(image), extractor(image, planar=True)
    finally:
        torch.set_num_threads(threads)
    assert [tuple(m.shape) for m in two] == [tuple(m.shape) for m in planar] == [tuple(m.shape) for m in one]
    assert all(torch.equal(a, b) and a.stride() == b.stride() for a, b in zip(two, one))
    assert all(torch.equal(a, b) and a.is_contiguous() for a, b in zip(planar, one))
    context = 32  # block 7's (RF 59 px) in whole cells of 8 px
    bands = _row_bands(extractor.padded_input(image, context), context, 8, 2)
    assert len(bands) == (2 if shape[0] == 1 and shape[1] >= 4 * context else 1)


def test_tapped_features_equal_the_truncated_backbone(cnn):
    """Folding the BatchNorms and reading through the feature-extraction graph change nothing but rounding."""
    features = torchvision.models.get_model("mobilenet_v2", weights=BACKBONES["mobilenet_v2"].weights).features
    image = torch.from_numpy(textured_scene(18, 64))[None]
    tapped = MultiTapExtractor(features, ("3",), (0.485, 0.456, 0.406), (0.229, 0.224, 0.225))(image)[0]
    truncated = FeatureExtractor.from_torchvision("mobilenet_v2", depth=4)(image)
    torch.testing.assert_close(tapped, truncated, atol=1e-3, rtol=1e-3)


def test_peaks_of_stacked_maps_are_each_map_s_own():
    """Maps of different sizes stacked with -inf past each (``stacked_maps``) give the peaks that each map
    gives alone, also where a smaller map's peak lies on its own last row or column."""
    torch.manual_seed(0)
    maps = [torch.randn(2, 9, 12), torch.randn(2, 7, 5), torch.randn(2, 4, 12)]
    maps[1][0, 6, 2] = maps[1][1, 3, 4] = 10.0  # on the last row / column of the 7 x 5 map
    stacked, rows, cols = stacked_maps(maps)
    assert stacked.shape == (2, 3, 9, 12) and rows.tolist() == [9, 7, 4] and cols.tolist() == [12, 5, 12]
    row, col, peak = refined_peak(stacked.flatten(0, 1), (rows.repeat(2), cols.repeat(2)))
    for s, scores in enumerate(maps):
        want = torch.stack(refined_peak(scores), -1)
        torch.testing.assert_close(torch.stack([row, col, peak], -1).view(2, 3, 3)[:, s], want, atol=0, rtol=0)
    at = torch.stack([row, col], -1).view(2, 3, 2)[:, 1]
    assert float(at[0, 0]) == 6.0 and float(at[1, 1]) == 4.0  # the border axis stays on its cell


def test_map_on_threads_shares_items_out_keeping_order_mode_and_errors():
    """With 2 torch threads both threads take items (the first two calls wait for each other at a barrier),
    each on one intra-op thread in the caller's inference mode, results in the items' order; with 4 threads
    and 2 items, two threads on 2 each; a worker's error reaches the caller only once the other thread has
    finished its item, and no item is taken after it; with 1 thread it is a plain loop on the caller's thread."""
    threads = torch.get_num_threads()
    seen = []
    both_taking = threading.Barrier(2)

    def work(item: int) -> int:
        if item < 2:
            both_taking.wait(timeout=60)  # broken (an error) unless a second thread takes item 1 meanwhile
        seen.append((threading.get_ident(), torch.get_num_threads(), torch.is_inference_mode_enabled()))
        return item * item

    try:
        torch.set_num_threads(2)
        with torch.inference_mode():
            assert map_on_threads(work, range(6)) == [0, 1, 4, 9, 16, 25]
        assert len({ident for ident, _, _ in seen}) == 2 and {(n, mode) for _, n, mode in seen} == {(1, True)}
        assert torch.get_num_threads() == 2
        torch.set_num_threads(4)
        seen.clear()
        both_taking.reset()
        assert map_on_threads(work, range(2)) == [0, 1] and {n for _, n, _ in seen} == {2}

        torch.set_num_threads(2)
        failing, finished, taken = threading.Event(), [], []

        def fails_on_1(item: int) -> int:
            taken.append(item)
            if item == 1:
                failing.set()
                raise ValueError("item 1")
            if item == 0:
                failing.wait(timeout=60)  # item 0 is still running when item 1 fails
                finished.append(item)
            return item

        with pytest.raises(ValueError, match="item 1"):
            map_on_threads(fails_on_1, range(12))
        assert finished == [0] and sorted(taken) == [0, 1]  # waited for item 0; nobody took item 2
        torch.set_num_threads(1)
        seen.clear()
        assert map_on_threads(work, range(2, 5)) == [4, 9, 16]
        assert {ident for ident, _, _ in seen} == {threading.get_ident()}
    finally:
        torch.set_num_threads(threads)


def test_hncc_on_two_threads_matches_as_on_one(hncc):
    """The taps' NCC shared out between two threads (``map_on_threads``) gives the one-thread match."""
    image = torch.from_numpy(textured_scene(12))[None]
    template = image[:, 80:112, 140:172].clone()
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = hncc.match_with_places(image, template, 3)
        torch.set_num_threads(2)
        two = hncc.match_with_places(image, template, 3)
    finally:
        torch.set_num_threads(threads)
    torch.testing.assert_close(two[0], one[0], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(two[1][0], one[1][0], atol=1e-5, rtol=1e-5)
    assert abs(float(one[0][0, 0]) - 156) < 1.5 and abs(float(one[0][0, 1]) - 96) < 1.5


@pytest.mark.parametrize("row, col, h, w", [(40, 40, 32, 32), (101, 150, 32, 32), (190, 23, 48, 20), (0, 224, 32, 32),
                                            (120, 60, 12, 14)])
def test_hncc_finds_a_cut_template_of_any_size(hncc, row, col, h, w):
    image = textured_scene(4)
    x, y, score = hncc.match(image, image[row:row + h, col:col + w].copy())
    assert abs(x - (col + w / 2)) < 1 and abs(y - (row + h / 2)) < 1 and score > 0.7


@pytest.mark.parametrize("factor", [0.75, 1.0, 1.3])
def test_hncc_estimates_the_targets_scale(hncc, factor):
    """The template is a 32 px view of a region the image shows ``factor`` times as large."""
    image = textured_scene(17)
    side = round(32 * factor)
    template = cv2.resize(image[100:100 + side, 80:80 + side], (32, 32), interpolation=cv2.INTER_AREA)
    x, y, _, sigma = hncc.match_with_scale(torch.from_numpy(image)[None], torch.from_numpy(template)[None])[0].tolist()
    assert abs(x - (80 + side / 2)) < 2 and abs(y - (100 + side / 2)) < 2
    assert abs(np.log(sigma / factor)) < 0.1  # within about half a step (2^(1/4)) of the scale grid


def test_hncc_batched_equals_unbatched_and_broadcasts(hncc):
    images = np.stack([textured_scene(s) for s in (5, 6, 7)])
    templates = np.stack([images[0, 10:42, 20:52], images[1, 120:152, 90:122], images[2, 200:232, 180:212]])
    batched = hncc.match_batch(torch.from_numpy(images), torch.from_numpy(templates))
    single = torch.tensor([hncc.match(i, t) for i, t in zip(images, templates)])
    torch.testing.assert_close(batched, single, atol=1e-4, rtol=0)
    prepared = hncc.prepare(torch.from_numpy(templates[:1]))  # one template over two different images
    both = hncc.match_with_scale(torch.from_numpy(images[:2]), prepared)
    assert both.shape == (2, 4)
    for k in range(2):
        torch.testing.assert_close(both[k], hncc.match_with_scale(torch.from_numpy(images[k:k + 1]), prepared)[0])
    image, template, _ = look_alike_scene(3, 1)  # an ambiguous frame: its verification broadcasts too
    prepared = hncc.prepare(torch.from_numpy(template)[None])
    both = hncc.match_with_scale(torch.from_numpy(np.stack([textured_scene(5), image])), prepared)
    torch.testing.assert_close(both[1], hncc.match_with_scale(torch.from_numpy(image)[None], prepared)[0])


def look_alike_scene(seed: int, shift: int) -> tuple[np.ndarray, np.ndarray, tuple[float, float]]:
    """A textured scene with a template pasted at (43, 41) + ``shift`` px and a copy of it blurred by
    0.8 px pasted at (150, 170): (image, template, the exact copy's centre x, y in px)."""
    image = textured_scene(seed)
    template = textured_scene(100 + seed)[60:92, 60:92].copy()
    image[41 + shift:73 + shift, 43 + shift:75 + shift] = template
    image[170:202, 150:182] = cv2.GaussianBlur(template, (0, 0), 0.8)
    return image, template, (59.0 + shift, 57.0 + shift)


def test_hncc_leaves_a_clear_peak_alone(hncc):
    unverified = HierarchicalNCCMatcher(hncc.extractor, hncc.weights, hncc.centrings, verification=None)
    image = textured_scene(4)
    template = torch.from_numpy(image[101:133, 150:182].copy())[None]
    prepared = hncc.prepare(template)
    fused, stride = hncc.fused_maps(torch.from_numpy(image)[None], prepared)
    assert hncc._ambiguous_places(fused, stride, prepared) == [None]
    torch.testing.assert_close(hncc.match_with_scale(torch.from_numpy(image)[None], prepared),
                               unverified.match_with_scale(torch.from_numpy(image)[None], unverified.prepare(template)),
                               atol=0, rtol=0)


@pytest.mark.parametrize("seed, shift", [(3, 1), (4, 3), (6, 1)])
def test_hncc_verification_finds_the_exact_copy_that_the_coarse_grid_loses(hncc, seed, shift):
    """At stride 2-4 a sharp copy and a blurred one score alike and the blurred one wins here; at
    twice the resolution (the verification's crops) the exact copy wins, to a pixel."""
    unverified = HierarchicalNCCMatcher(hncc.extractor, hncc.weights, hncc.centrings, verification=None)
    image, template, (x, y) = look_alike_scene(seed, shift)
    image, template = torch.from_numpy(image)[None], torch.from_numpy(template)[None]
    coarse = unverified.match_with_scale(image, unverified.prepare(template))[0]
    assert abs(coarse[0] - 166) < 2 and abs(coarse[1] - 186) < 2  # the blurred copy's centre
    verified = hncc.match_with_scale(image, hncc.prepare(template))[0]
    assert abs(verified[0] - x) < 1 and abs(verified[1] - y) < 1 and verified[3].log().abs() < 0.1


def test_hncc_verification_equals_a_pass_over_the_whole_image_at_its_resolution(hncc):
    """Crops start on the finer grid of the whole enlarged image, so a verified peak is that of the
    whole-image pass at every offset of the target (crops off that grid lowered an exact copy's score
    from 0.76 to 0.61 and moved its peak by up to 1.3 px). What remains is the crops' own channel
    means ("image" centring): under 0.01 px and 0.01 in score here."""
    finer = HierarchicalNCCMatcher(hncc.extractor, hncc.weights, ("image",) * 3, verification=None,
                                   min_template_side=round(32 * hncc.verification.enlarge))
    for shift in range(4):
        image, template, _ = look_alike_scene(0, shift)
        prepared = hncc.prepare(torch.from_numpy(template)[None])
        whole = finer.match_with_scale(torch.from_numpy(image)[None], finer.prepare(torch.from_numpy(template)[None]))[0]
        verified = hncc._verified(torch.from_numpy(image), whole[None, :2], prepared.verifiers[0])
        torch.testing.assert_close(verified, whole, atol=0.02, rtol=0)


def test_verified_cnn_first_pass_is_the_paper_matcher_s_and_leaves_a_clear_peak_alone(cnn):
    verified = make_matcher("paper_verified")
    first_pass = make_matcher(PRESETS["paper_verified"].replace(verification=None))
    assert verified.name == "paper_verified" and not verified.estimates_scale  # one scale: sigma is 1
    assert verified.verification is not None and first_pass.verification is None
    for seed in (4, 5):
        image = textured_scene(seed)
        images, template = torch.from_numpy(image)[None], torch.from_numpy(image[101:133, 150:182].copy())[None]
        expected = cnn.match_batch(images, cnn.prepare(template))
        torch.testing.assert_close(first_pass.match_batch(images, first_pass.prepare(template)), expected, atol=1e-4, rtol=0)
        torch.testing.assert_close(verified.match_batch(images, verified.prepare(template)), expected, atol=1e-4, rtol=0)


@pytest.mark.parametrize("seed, shift", [(2, 0), (7, 2)])
def test_verified_cnn_finds_the_exact_copy_where_the_paper_matcher_takes_the_blurred_one(cnn, seed, shift):
    """On these scenes; on others of ``look_alike_scene`` the 2x crops pick the blurred copy instead
    (the benchmark frames decide: docs/design.md, "A verified single layer")."""
    image, template, (x, y) = look_alike_scene(seed, shift)
    image, template = torch.from_numpy(image)[None], torch.from_numpy(template)[None]
    coarse = cnn.match_batch(image, cnn.prepare(template))[0]
    assert abs(coarse[0] - 166) < 2 and abs(coarse[1] - 186) < 2  # the blurred copy's centre
    verified = make_matcher("paper_verified")
    found = verified.match_batch(image, verified.prepare(template))[0]
    assert abs(found[0] - x) < 1 and abs(found[1] - y) < 1


def test_the_verified_preset_taps_the_paper_s_fixed_layer_and_the_paper_preset_is_not_verified():
    assert PRESETS["paper_verified"].taps == (str(BACKBONES["mobilenet_v2"].depth - 1),)  # the paper layer's block
    assert PRESETS["paper_verified"].scales == PRESETS["paper"].scales == (1.0,)
    with pytest.raises(ValueError, match="unknown matcher 'cnn_vgg16_verified'"):
        make_matcher("cnn_vgg16_verified")
    assert type(make_matcher("paper")) is DeepNCCMatcher  # the default task's matcher is not verified


def half_hidden_scene(seed: int, side: str) -> tuple[np.ndarray, np.ndarray]:
    """``look_alike_scene``'s layout (no shift) with the exact copy's ``side`` half ("left" or "top")
    covered by another texture and the look-alike blurred by 3 px: (image, template); the exact
    copy's centre is (59, 57) px, the look-alike's (166, 186)."""
    image = textured_scene(seed)
    template = textured_scene(100 + seed)[60:92, 60:92].copy()
    image[41:73, 43:75] = template
    cover = textured_scene(200 + seed)[10:42, 10:42]
    if side == "left":
        image[41:73, 43:59] = cover[:, :16]
    else:
        image[41:57, 43:75] = cover[:16]
    image[170:202, 150:182] = cv2.GaussianBlur(template, (0, 0), 3.0)
    return image, template


@pytest.mark.parametrize("seed, side", [(2, "left"), (4, "top"), (6, "left")])
def test_hncc_halves_finds_a_half_hidden_target_where_the_whole_template_takes_a_look_alike(hncc, halves, seed, side):
    """On these scenes; on others of ``half_hidden_scene`` both find the target, or both lose it. The
    cover still shifts the deep taps' peak a little (up to 2.3 px here): their cells see past the half."""
    image, template = half_hidden_scene(seed, side)
    x, y, _ = hncc.match(image, template)
    assert abs(x - 59) > 50  # the whole template scores the blurred look-alike (or the table) higher
    x, y, _ = halves.match(image, template)
    assert abs(x - 59) < 3 and abs(y - 57) < 3


def test_hncc_halves_finds_whole_targets_and_their_scale(halves):
    from pipeline.perception.hierarchical import template_parts

    assert halves.name == HALVES.name == "robust(look_alikes=None)" and halves.config == HALVES
    assert halves.parts == "halves" and halves.estimates_scale
    features = torch.zeros(1, 2, 5, 4)
    assert [(tuple(part.shape[-2:]), offset) for part, offset in template_parts(features, "halves")] == [
        ((2, 4), (0, 0)), ((3, 4), (2, 0)), ((5, 2), (0, 0)), ((5, 2), (0, 2))]
    assert [offset for _, offset in template_parts(torch.zeros(1, 2, 1, 4), "halves")] == [(0, 0)]  # one row: whole
    image = textured_scene(4)
    for row, col in ((40, 40), (190, 23)):
        x, y, score = halves.match(image, image[row:row + 32, col:col + 32].copy())
        assert abs(x - (col + 16)) < 1 and abs(y - (row + 16)) < 1 and score > 0.7
    image = textured_scene(17)
    template = cv2.resize(image[100:139, 80:119], (32, 32), interpolation=cv2.INTER_AREA)  # shown 1.22x larger
    x, y, _, sigma = halves.match_with_scale(torch.from_numpy(image)[None], torch.from_numpy(template)[None])[0].tolist()
    assert abs(x - 99.5) < 2 and abs(y - 119.5) < 2 and abs(np.log(sigma / (39 / 32))) < 0.1


def look_alike_crowd(seed: int, blur: float) -> tuple[np.ndarray, np.ndarray]:
    """``look_alike_scene``'s exact copy (centre (59, 57) px) among four copies blurred by ``blur`` px,
    at (166, 186), (196, 46), (46, 206) and (126, 126): (image, template)."""
    image = textured_scene(seed)
    template = textured_scene(100 + seed)[60:92, 60:92].copy()
    image[41:73, 43:75] = template
    for row, col in ((170, 150), (30, 180), (190, 30), (110, 110)):
        image[row:row + 32, col:col + 32] = cv2.GaussianBlur(template, (0, 0), blur)
    return image, template


@pytest.mark.parametrize("seed, blur", [(1, 0.8), (5, 1.2), (10, 0.8)])
def test_hncc_halves_verify_five_places_and_find_the_exact_copy_behind_three_look_alikes(halves, seed, blur):
    """On the first grid the exact copy is the 4th or 5th place here: 3 verified places (hncc's
    number) take a blurred copy, the halves' 5 find it. On other scenes of ``look_alike_crowd`` both
    find it, or both take a copy."""
    assert halves.verification == PART_VERIFICATIONS["halves"] and halves.verification.candidates == 5
    assert halves.config.to_record()["verification"]["candidates"] == 5
    assert PRESETS["scale"].to_record()["verification"]["candidates"] == 3  # the scale preset's is unchanged
    image, template = look_alike_crowd(seed, blur)
    three = HierarchicalNCCMatcher(halves.extractor, halves.weights, halves.centrings, parts="halves",
                                   verification=Verification(candidates=3))
    x, y, _ = three.match(image, template)
    assert abs(x - 59) > 50 or abs(y - 57) > 50
    x, y, _ = halves.match(image, template)
    assert abs(x - 59) < 2 and abs(y - 57) < 2


def look_alike_in_picture(seed: int, noise: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A template cut from the centre of a picture that also shows a look-alike (the template with its
    right quarter of another texture); the search image holds the target with pixel noise of std
    ``noise`` (centre (76, 166) px) and the look-alike unchanged (centre (186, 56)): (picture, image, template)."""
    rng = np.random.default_rng(seed)
    template = textured_scene(100 + seed)[60:92, 60:92].copy()
    look_alike = template.copy()
    look_alike[:, -8:] = textured_scene(200 + seed)[10:42, 10:18]
    picture = textured_scene(seed)
    picture[112:144, 112:144] = template
    picture[40:72, 180:212] = look_alike
    image = textured_scene(50 + seed)
    image[150:182, 60:92] = np.clip(template + rng.normal(0, noise, template.shape), 0, 255).astype(np.uint8)
    image[40:72, 170:202] = look_alike
    return picture, image, template


@pytest.mark.parametrize("seed, noise", [(2, 15), (4, 8), (5, 8)])
def test_look_alikes_seen_in_the_template_s_picture_are_explained_away(hncc, seed, noise):
    """The look-alike scores above the noisy target and hncc takes it; cut from the picture, it
    explains its own place better than the template does, and the target wins. Without the
    picture (``prepare``) the matcher is hncc, bit for bit. On other seeds of this scene both
    find the target, or both take the look-alike."""
    from dataclasses import asdict

    from pipeline.perception.base import TemplateContext
    from pipeline.servo_state import goal_contexts

    look_alikes = make_matcher(PRESETS["scale"].replace(look_alikes=LOOK_ALIKES))
    assert look_alikes.uses_context and not hncc.uses_context
    assert look_alikes.config.needs_context and not hncc.config.needs_context
    assert look_alikes.config.to_record()["look_alikes"] == asdict(look_alikes.look_alikes) == asdict(LOOK_ALIKES)
    assert PRESETS["scale"].to_record()["look_alikes"] is None
    picture, image, template = look_alike_in_picture(seed, noise)
    x, y, _ = hncc.match(image, template)
    assert abs(x - 186) < 3 and abs(y - 56) < 3
    image, template = torch.from_numpy(image)[None], torch.from_numpy(template)[None]
    torch.testing.assert_close(look_alikes.match_with_scale(image, look_alikes.prepare(template)),
                               hncc.match_with_scale(image, hncc.prepare(template)), atol=0, rtol=0)
    prepared = look_alikes.prepare_in_context(template, goal_contexts(torch.from_numpy(picture)[None]))
    assert prepared.look_alikes[0].count == look_alikes.look_alikes.count
    x, y, _ = look_alikes.match_batch(image, prepared)[0].tolist()
    assert abs(x - 76) < 2 and abs(y - 166) < 2
    with pytest.raises(ValueError, match="one context picture and one"):
        look_alikes.prepare_in_context(template, TemplateContext(torch.from_numpy(picture)[None], torch.zeros(1, 3)))


@pytest.mark.parametrize("seed, side, visible", [(2, "left", "right"), (4, "top", "bottom")])
def test_explain_names_the_half_that_scored_a_half_hidden_target(halves, seed, side, visible):
    image, template = half_hidden_scene(seed, side)
    image, prepared = torch.from_numpy(image)[None], halves.prepare(torch.from_numpy(template)[None])
    explanation = halves.explain(image, prepared)
    assert explanation.match == tuple(halves.match_with_scale(image, prepared)[0].tolist())
    assert explanation.part_names == ("top", "bottom", "left", "right")
    assert set(explanation.best_parts().values()) == {visible}  # on both taps
    assert explanation.look_alike_boxes == [] and explanation.look_alike_scores == []
    with pytest.raises(ValueError, match="one image and one template"):
        halves.explain(image.expand(2, -1, -1, -1), prepared)


def test_explain_shows_the_look_alikes_cut_out_and_adds_up_to_the_match_score(tmp_path):
    """Unverified, the match's score is the tap-weighted best part less the weighted best look-alike at
    its cell; the picture of it is written."""
    from pipeline.servo_state import goal_contexts
    import matplotlib.pyplot as plt

    from pipeline.viz import save_match_explanations

    matcher = make_matcher(PRESETS["robust"].replace(verification=None))
    picture, image, template = look_alike_in_picture(2, 15)
    prepared = matcher.prepare_in_context(torch.from_numpy(template)[None], goal_contexts(torch.from_numpy(picture)[None]))
    explanation = matcher.explain(torch.from_numpy(image)[None], prepared)
    assert (180, 40, 32, 32) in [tuple(box) for box in explanation.look_alike_boxes]  # the look-alike's place
    assert len(explanation.look_alike_scores) == len(explanation.look_alike_boxes) == matcher.look_alikes.count
    weights = np.array([matcher.weights[k] for k in prepared.taps]) / sum(matcher.weights[k] for k in prepared.taps)
    best_parts = np.array([max(scores) for scores in explanation.part_scores.values()])
    fused = weights @ best_parts - matcher.look_alikes.weight * max(explanation.look_alike_scores)
    assert explanation.match[2] == pytest.approx(fused, abs=1e-4)
    assert explanation.first_grid_score == pytest.approx(explanation.match[2], abs=0.02)  # unverified: the same grid
    row = dict(goal_image=picture, template_box=(112, 112, 32, 32), image=image, explanation=explanation)
    one = plt.imread(save_match_explanations(tmp_path / "one.png", [row])).shape
    two = plt.imread(save_match_explanations(tmp_path / "two.png", [row, row | dict(label="again")])).shape
    assert two[1] == one[1] and two[0] > 1.8 * one[0]  # a row per explanation


def test_explain_scores_the_true_target_s_place_beside_the_match(cnn, hncc):
    """Given the true target's centre, an explanation says how the matcher scored that place: the paper's
    matcher finds the noisy target (its place scores the match's score) and scores the look-alike below it;
    hncc takes the look-alike, scoring the target's place below its match."""
    picture, image, template = look_alike_in_picture(2, 15)
    image, template = torch.from_numpy(image)[None], torch.from_numpy(template)[None]
    target, look_alike = (76, 166), (186, 56)
    prepared = cnn.prepare(template)
    explanation = cnn.explain(image, prepared, target_px=target)
    assert explanation.match[:3] == pytest.approx(tuple(cnn.match_batch(image, prepared)[0].tolist()), abs=1e-6)
    assert explanation.match[3] == 1.0 and explanation.part_names == ("whole",)
    assert np.hypot(explanation.match[0] - target[0], explanation.match[1] - target[1]) < 2
    assert explanation.target_score == pytest.approx(explanation.match[2], abs=0.01)
    assert 0.5 < cnn.explain(image, prepared, target_px=look_alike).target_score < explanation.match[2] - 0.02
    assert explanation.first_grid_score == pytest.approx(explanation.match[2], abs=0.01)
    assert cnn.explain(image, prepared).target_score is None
    prepared = hncc.prepare(template)
    explanation = hncc.explain(image, prepared, target_px=target)
    assert np.hypot(explanation.match[0] - look_alike[0], explanation.match[1] - look_alike[1]) < 4
    assert explanation.target_score < explanation.first_grid_score - 0.05
    assert hncc.explain(image, prepared, target_px=(2, 2)).target_score == -np.inf  # no 32 px template centres there


def test_benchmark_misses_are_sorted_by_the_target_s_score_against_the_match_s(hncc):
    """hncc takes the look-alike: a miss whose target's place the first grid scored below the match's; the same
    image with the target's mask moved into a corner, where no template centre lies, is a miss off the grid."""
    from pipeline.matching_benchmark import MISS_CAUSES, Frames, miss_causes, miss_causes_table

    _, image, template = look_alike_in_picture(2, 15)
    masks = np.zeros((2, *image.shape[:2]), bool)
    masks[0, 150:182, 60:92] = True
    masks[1, :4, :4] = True
    frames = Frames(seeds=np.arange(2), images=np.stack([image] * 2), templates=np.stack([template] * 2),
                    target_masks=masks, centroids=np.array([[76.0, 166.0], [2.0, 2.0]]), light_params=np.zeros((2, 4)),
                    object_kinds=np.zeros((2, 1), int), object_colours=np.zeros((2, 1, 3)))
    predictions = np.stack([hncc.match_batch(torch.from_numpy(image)[None], torch.from_numpy(template)[None])[0].numpy()] * 2)
    causes = miss_causes(hncc, frames, predictions)
    assert causes["target_off_grid"] == 1 and causes["near_tie"] + causes["clear"] == 1
    assert causes["verification_moved"] == 0 and causes["margin_median"] > 0.05
    assert sum(causes[c] for c in MISS_CAUSES) == 2
    assert "| scale | 1 | 0 |" in miss_causes_table({"scale": {"miss_causes": causes}})
    hit = predictions.copy()
    hit[:, :2] = [76.0, 166.0]  # a hit is not a miss
    assert miss_causes(hncc, frames, hit)["target_off_grid"] == 1 and miss_causes(hncc, frames, hit)["near_tie"] == 0


def test_cascade_keeps_the_whole_template_s_clear_match_and_escalates_a_near_tie(hncc, halves):
    """Where the whole template's runner-up place scores at most ``cascade`` of its best, the cascade's match
    is hncc's unverified one, bit for bit; where a half-hidden target and a blurred look-alike tie, the frame
    goes on to the halves (no picture here, so no look-alikes) and finds the target. A batch mixing both
    decides each image as alone; explanations and ``last_escalated`` say which pass decided."""
    cascade = make_matcher("robust_cascade")
    assert cascade.cascade == CASCADE == 0.7 and cascade.config.to_record()["cascade"] == 0.7
    assert PRESETS["robust"].to_record()["cascade"] is None
    assert cascade.config == PRESETS["robust"].replace(cascade=CASCADE)  # robust behind the first pass
    unverified = HierarchicalNCCMatcher(hncc.extractor, hncc.weights, hncc.centrings, verification=None)
    clear = textured_scene(4)
    clear_template = clear[101:133, 150:182].copy()
    hidden, hidden_template = half_hidden_scene(2, "left")
    images = torch.from_numpy(np.stack([clear, hidden]))
    templates = torch.from_numpy(np.stack([clear_template, hidden_template]))
    stood = cascade.match_with_scale(images[:1], cascade.prepare(templates[:1]))
    torch.testing.assert_close(stood, unverified.match_with_scale(images[:1], unverified.prepare(templates[:1])),
                               atol=0, rtol=0)
    escalated = cascade.match_with_scale(images[1:], cascade.prepare(templates[1:]))
    torch.testing.assert_close(escalated, halves.match_with_scale(images[1:], halves.prepare(templates[1:])),
                               atol=0, rtol=0)
    assert np.hypot(float(escalated[0, 0]) - 59, float(escalated[0, 1]) - 57) < 3
    x, y, _ = hncc.match(hidden, hidden_template)  # the whole template alone takes the look-alike
    assert np.hypot(x - 166, y - 186) < 4
    both = cascade.match_with_scale(images, cascade.prepare(templates))
    torch.testing.assert_close(both, torch.cat([stood, escalated]), atol=1e-4, rtol=0)
    assert cascade.last_escalated.tolist() == [False, True]  # what the servo state reports per step
    cascade.match_with_places(images[:1], cascade.prepare(templates[:1]), 3)
    assert cascade.last_escalated.tolist() == [False] and hncc.last_escalated is None
    explanations = [cascade.explain(images[i:i + 1], cascade.prepare(templates[i:i + 1])) for i in range(2)]
    assert [e.escalated for e in explanations] == [False, True]
    assert cascade.stands(images, cascade.prepare(templates)).tolist() == [True, False]
    assert hncc.stands(images, hncc.prepare(templates)).tolist() == [False, False]
    assert explanations[0].part_names == ("whole",) and explanations[1].part_names == PART_NAMES["halves"]
    assert hncc.explain(images[:1], hncc.prepare(templates[:1])).escalated is None
    with pytest.raises(ValueError, match="escalates to the template's halves or its look-alikes"):
        HierarchicalNCCMatcher(cascade=0.7)
    with pytest.raises(ValueError, match="ratio in"):
        HierarchicalNCCMatcher(parts="halves", cascade=1.5)


def test_a_zero_weight_leaves_its_tap_out_and_the_pass_stops_before_it(hncc):
    """hncc at one scale with block 7's weight 0 matches as a matcher built on blocks 1 and 4 alone, to the
    bit, and its backbone pass runs only up to block 4's expansion (``--tap-weights 1 2 0``), also built from
    the scale preset's configuration with those tap weights."""
    three = HierarchicalNCCMatcher(hncc.extractor, (1.0, 2.0, 0.0), hncc.centrings, scales=(1.0,), verification=None)
    two = HierarchicalNCCMatcher(MultiTapExtractor.from_torchvision("mobilenet_v2", ("1", "4.conv.0")), (1.0, 2.0),
                                 hncc.centrings[:2], scales=(1.0,), verification=None)
    image = textured_scene(4)
    template = torch.from_numpy(image[101:133, 150:182].copy())[None]
    prepared = three.prepare(template)
    assert prepared.taps == (0, 1)
    three.extractor._graphs.clear()
    matched = three.match_with_scale(torch.from_numpy(image)[None], prepared)
    assert list(three.extractor._graphs) == [("1", "4.conv.0")]
    torch.testing.assert_close(matched, two.match_with_scale(torch.from_numpy(image)[None], two.prepare(template)),
                               atol=0, rtol=0)
    configured = make_matcher(PRESETS["scale"].replace(scales=(1.0,), tap_weights=(1.0, 2.0, 0.0), verification=None))
    assert configured.weights == (1.0, 2.0, 0.0) and configured.verification is None and not configured.estimates_scale
    torch.testing.assert_close(configured.match_with_scale(torch.from_numpy(image)[None], configured.prepare(template)),
                               matched, atol=0, rtol=0)


def test_hncc_refuses_bad_settings():
    with pytest.raises(ValueError, match=r"one non-negative weight per tap \(0\)"):
        HierarchicalNCCMatcher(MultiTapExtractor(torchvision.models.mobilenet_v2().features, ("0",), (0,) * 3,
                                                 (1,) * 3), weights=(1.0, 1.0))
    with pytest.raises(ValueError, match="no tap hierarchy"):
        HierarchicalNCCMatcher("resnet18")
    with pytest.raises(ValueError, match="verification needs >= 2 candidates"):
        HierarchicalNCCMatcher(verification=Verification(candidates=1))
    with pytest.raises(ValueError, match="parts must be one of"):
        HierarchicalNCCMatcher(parts="quarters")
    with pytest.raises(ValueError, match="look_alikes needs count >= 1"):
        HierarchicalNCCMatcher(look_alikes=LookAlikes(weight=0.0))
    with pytest.raises(ValueError, match="look_alikes' parts must be one of"):
        HierarchicalNCCMatcher(look_alikes=LookAlikes(parts="thirds"))


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_equals_cpu(cnn):
    images = torch.from_numpy(np.stack([textured_scene(11), textured_scene(12)]))
    templates = images[:, 50:82, 60:92]
    cuda = DeepNCCMatcher(copy.deepcopy(cnn.extractor), device="cuda").match_batch(images, templates)
    torch.testing.assert_close(cuda, cnn.match_batch(images, templates), atol=1e-3, rtol=0)


# ---------------------------------------------------------------- weights
def test_mobilenet_weights_are_torchvisions_imagenet_file(cnn):
    path = checkpoint_path(BACKBONES["mobilenet_v2"].weights)
    assert path.name == MOBILENET_V2_FILE and has_expected_hash(path)
    saved = torch.load(path, map_location="cpu", weights_only=True)
    body = cnn.extractor.body.state_dict()
    for name, tensor in body.items():
        torch.testing.assert_close(tensor, saved[f"features.{name}"])
    assert body["0.1.running_var"].std() > 0.1  # trained BatchNorm statistics, not an init's ones


def test_seeding_is_offline_and_idempotent(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    path = seed_mobilenet_v2()
    assert path == tmp_path / "hub" / "checkpoints" / MOBILENET_V2_FILE and has_expected_hash(path)
    copied = path.stat()
    assert seed_mobilenet_v2() == path
    again = path.stat()  # a good copy is left as it is: the same file, not written again
    assert (again.st_ino, again.st_mtime_ns, again.st_size) == (copied.st_ino, copied.st_mtime_ns, copied.st_size)


def test_the_real_weight_file_has_its_declared_full_sha256(cnn):
    path = checkpoint_path(BACKBONES["mobilenet_v2"].weights)
    assert sha256(path) == SHA256[MOBILENET_V2_FILE] and len(SHA256[MOBILENET_V2_FILE]) == 64


@pytest.mark.parametrize("damage", ["flipped byte", "truncated"])
def test_a_damaged_weight_file_is_refused_with_the_command_that_restores_it(tmp_path, monkeypatch, damage):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    path = seed_mobilenet_v2()
    data = bytearray(path.read_bytes())
    if damage == "flipped byte":
        data[len(data) // 2] ^= 0x01
    else:
        del data[len(data) // 2:]
    path.write_bytes(bytes(data))
    for build in (lambda: make_matcher("paper"), lambda: make_matcher("scale")):
        with pytest.raises(CorruptWeightsError) as error:
            build()
        message = str(error.value)
        assert "\n" not in message and str(path) in message and "make setup" in message
    assert path.read_bytes() == bytes(data)  # refused, not rewritten behind the caller's back
    assert seed_mobilenet_v2() == path and sha256(path) == SHA256[MOBILENET_V2_FILE]  # the named fix works
    assert make_matcher("paper").name == "paper"


@pytest.mark.parametrize("kind", ["cnn", "hncc"])
@pytest.mark.parametrize("backbone", sorted(BACKBONES))
def test_missing_weights_say_which_file_and_where(tmp_path, monkeypatch, backbone, kind):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    with pytest.raises(MissingWeightsError) as error:
        make_matcher(MatcherConfig({"cnn": "single_layer", "hncc": "fused"}[kind], backbone=backbone))
    message = str(error.value)
    assert checkpoint_path(BACKBONES[backbone].weights).name in message
    assert str(tmp_path / "hub" / "checkpoints") in message and "TORCH_HOME" in message


@pytest.mark.skipif(not checkpoint_path(BACKBONES["vgg16"].weights).is_file(), reason="VGG-16 weights not in the cache")
def test_vgg16_finds_a_cut_template():
    image = textured_scene(13)
    x, y, _ = make_matcher(MatcherConfig(backbone="vgg16")).match(image, image[70:102, 130:162].copy())
    assert abs(x - 146) < 1 and abs(y - 86) < 1


# ---------------------------------------------------------------- input errors
@pytest.mark.parametrize("image, template, error, words", [
    (np.zeros((20, 20, 3), np.uint8), np.zeros((32, 32, 3), np.uint8), ValueError, "larger than the image"),
    (np.zeros((64, 64, 3), np.float32), np.zeros((32, 32, 3), np.uint8), TypeError, "uint8"),
    (np.zeros((64, 64), np.uint8), np.zeros((32, 32, 3), np.uint8), ValueError, "(H, W, 3)"),
    (np.zeros((64, 64, 4), np.uint8), np.zeros((32, 32, 3), np.uint8), ValueError, "(B, H, W, 3)"),
])
@pytest.mark.parametrize("name", ["pixel_ncc", "sift", "paper", "scale"])
def test_bad_inputs_raise_clear_errors(cnn, name, image, template, error, words):
    with pytest.raises(error, match=words.replace("(", r"\(").replace(")", r"\)")):
        make_matcher(name).match(image, template)


def test_template_count_must_match_the_images(cnn):
    images = torch.from_numpy(np.stack([textured_scene(16)] * 3))
    with pytest.raises(ValueError, match="one template or one per image"):
        cnn.match_batch(images, images[:2, :32, :32])


def test_unknown_matcher_name_lists_the_choices():
    with pytest.raises(ValueError, match="robust_cascade"):  # the presets are listed
        make_matcher("cnn_resnet")
    assert set(PRESET_NAMES) == set(PRESETS) == {"paper", "paper_verified", "scale", "robust", "robust_cascade", "photo",
                                                 "pixel_ncc", "sift", "orb"}
    for name in ("cnn_mobilenet_v2", "hncc_mobilenet_v2", "hncc_mobilenet_v2_halves_lookalikes", "robust_halves", "Paper"):
        with pytest.raises(ValueError, match=f"unknown matcher '{name}'"):
            make_matcher(name)
    matcher = make_matcher("robust")
    assert (matcher.name, matcher.parts, matcher.look_alikes) == ("robust", "halves", LookAlikes())


# ---------------------------------------------------------------- classical baselines
@pytest.mark.parametrize("name", ["sift", "orb", "pixel_ncc"])
def test_baselines_find_a_textured_template(name):
    rng = np.random.default_rng(14)
    image = cv2.resize(rng.integers(0, 255, (64, 64, 3), dtype=np.uint8), (256, 256), interpolation=cv2.INTER_NEAREST)
    image = cv2.GaussianBlur(image, (0, 0), 1.0)
    x, y, score = make_matcher(name).match(image, image[90:122, 140:172].copy())
    assert abs(x - 156) < 1.5 and abs(y - 106) < 1.5 and score > 0


@pytest.mark.parametrize("name", ["sift", "orb"])
def test_keypoint_matchers_report_lost_on_a_flat_image(name):
    x, y, score = make_matcher(name).match(np.full((128, 128, 3), 128, np.uint8), textured_scene(15)[:32, :32].copy())
    assert np.isnan(x) and np.isnan(y) and score == 0.0
