"""Template matching on real image pairs (the KTM set published with the Deep-DIM repository).

A pair N is two frames of one video: ``pairNNNN_frm1_<seq>_<frame>.jpg`` (the template frame) and
``pairNNNN_frm2_<seq>_<frame>.jpg`` (the search frame), each with a ``.txt`` holding one box
``x,y,w,h`` in pixels (floats; x, y = top-left corner, pixel convention of ``base``). Three pairs
of the published set name both frames ``frm1``; the earlier frame number is then the template.

Protocol: the template is the frm1 image cut at its box (corners rounded to whole pixels, clipped
to the image); success at IoU threshold t means the box of the template's size (the frm1 box's w,
h) centred at the match overlaps the true frm2 box with IoU > t. Scores: the success AUC (mean
success rate over t = 0, 0.05, ..., 1), the rate of matches inside the true box, and the time per
match (template prepared beforehand, as in the scene benchmark). Published on this set: colour NCC
0.42, deep-feature NCC 0.67, DIM 0.71 (AUC).
"""

import re
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from tqdm import tqdm

from pipeline.perception.base import TemplateContext, TemplateMatcher
from pipeline.perception.explanation import example_rows
from pipeline.viz import save_match_explanations

IOU_THRESHOLDS = np.linspace(0.0, 1.0, 21)
FILE_PATTERN = re.compile(r"pair(\d+)_frm([12])_(.+)_(\d+)\.jpg$")


@dataclass
class ImagePair:
    """One pair: RGB uint8 frames and their (x, y, w, h) boxes in pixels."""
    name: str
    template_image: np.ndarray
    template_box: np.ndarray
    search_image: np.ndarray
    true_box: np.ndarray

    def template(self) -> np.ndarray:
        """The template: ``template_image`` cut at ``template_box`` (rounded corners, clipped)."""
        x0, y0, w, h = self.cut_box()
        return np.ascontiguousarray(self.template_image[y0:y0 + h, x0:x0 + w])

    def cut_box(self) -> tuple[int, int, int, int]:
        """(x, y, w, h) whole px of the template as cut from ``template_image``."""
        x, y, w, h = self.template_box
        height, width = self.template_image.shape[:2]
        x0, y0 = max(0, int(round(x))), max(0, int(round(y)))
        x1, y1 = min(width, int(round(x + w))), min(height, int(round(y + h)))
        return x0, y0, x1 - x0, y1 - y0

    def template_context(self) -> TemplateContext:
        """The template's picture (the frm1 image) and where it was cut, as a batch of one."""
        return TemplateContext(torch.from_numpy(self.template_image)[None],
                               torch.tensor([self.cut_box()], dtype=torch.float32))


def _read_box(path: Path) -> np.ndarray:
    try:
        box = np.array([float(v) for v in path.read_text().strip().split(",")])
    except (OSError, ValueError) as error:
        raise ValueError(f"{path}: expected one line 'x,y,w,h' in pixels ({error})") from error
    if box.shape != (4,) or box[2] <= 0 or box[3] <= 0:
        raise ValueError(f"{path}: expected one line 'x,y,w,h' with w, h > 0, got {path.read_text().strip()!r}")
    return box


def _read_rgb(path: Path) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise ValueError(f"{path}: not a readable image")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def load_pairs(folder: Path) -> list[ImagePair]:
    """Every pair in ``folder`` (file names as in the module docstring), ordered by pair number."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder} is not a folder of KTM pairs (pairNNNN_frm1_*.jpg/.txt, pairNNNN_frm2_*)")
    frames: dict[str, list[tuple[int, int, Path]]] = {}
    for path in sorted(folder.glob("pair*_frm*.jpg")):
        found = FILE_PATTERN.match(path.name)
        if found:
            frames.setdefault(found.group(1), []).append((int(found.group(2)), int(found.group(4)), path))
    if not frames:
        raise FileNotFoundError(f"no pairNNNN_frm[12]_<seq>_<frame>.jpg files in {folder}")
    pairs = []
    for number, files in sorted(frames.items()):
        if len(files) != 2:
            raise ValueError(f"pair {number} in {folder} has {len(files)} frames, expected 2: "
                             f"{[p.name for *_, p in files]}")
        (_, _, first), (_, _, second) = sorted(files)  # frm1 before frm2; same label: earlier frame first
        boxes = []
        for path in (first, second):
            if not path.with_suffix(".txt").is_file():
                raise FileNotFoundError(f"{path.with_suffix('.txt')} (the box of {path.name}) is missing")
            boxes.append(_read_box(path.with_suffix(".txt")))
        pairs.append(ImagePair(f"pair{number}", _read_rgb(first), boxes[0], _read_rgb(second), boxes[1]))
    return pairs


def box_iou(centres: np.ndarray, size: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """IoU of boxes of ``size`` (N, 2: w, h) centred at ``centres`` (N, 2: x, y) with ``boxes`` (N, 4:
    x, y, w, h); NaN centres (lost) give 0."""
    low = centres - size / 2
    high = low + size
    overlap = np.clip(np.minimum(high, boxes[:, :2] + boxes[:, 2:]) - np.maximum(low, boxes[:, :2]), 0, None)
    intersection = overlap.prod(1)
    union = size.prod(1) + boxes[:, 2:].prod(1) - intersection
    return np.nan_to_num(intersection / union, nan=0.0)


def score_matches(centres: np.ndarray, pairs: list[ImagePair]) -> dict:
    """Success AUC over IOU_THRESHOLDS, the success curve, and the centre-in-true-box rate."""
    template_size = np.stack([p.template_box[2:] for p in pairs])
    true_boxes = np.stack([p.true_box for p in pairs])
    iou = box_iou(centres, template_size, true_boxes)
    success = [(iou > t).mean() for t in IOU_THRESHOLDS]
    with np.errstate(invalid="ignore"):
        inside = ((centres >= true_boxes[:, :2]) & (centres < true_boxes[:, :2] + true_boxes[:, 2:])).all(1)
    return dict(auc=float(np.mean(success)), hit_rate=float(inside.mean()), success_curve=[float(s) for s in success],
                iou=iou)


def run_on_pairs(matcher: TemplateMatcher, pairs: list[ImagePair]) -> dict:
    """Match every pair (template prepared beforehand, in its picture, one match at batch 1, timed) and score it."""
    centres, seconds = zip(*(_timed_match(matcher, pair) for pair in tqdm(pairs, desc=matcher.name, unit="pair",
                                                                           leave=False)))
    result = score_matches(np.stack(centres).astype(np.float64), pairs)
    result["ms_per_match"] = float(np.median(seconds) * 1e3)
    return result


def _prepared_template(matcher: TemplateMatcher, pair: ImagePair):
    """``pair``'s template prepared by ``matcher`` in its picture. Callers keep it only while they match
    that pair: a small template is enlarged with its images (``min_template_side``), and its spectra at
    the enlarged maps' size took about 9 GB on KTM's smallest."""
    return matcher.prepare_in_context(torch.from_numpy(pair.template())[None], pair.template_context())


def _timed_match(matcher: TemplateMatcher, pair: ImagePair) -> tuple[np.ndarray, float]:
    """One pair's match (x, y) px and its seconds, the template prepared beforehand (untimed); the prepared
    template dies on return, before the next pair's is made."""
    prepared = _prepared_template(matcher, pair)
    image = torch.from_numpy(pair.search_image)[None]
    start = time.perf_counter()
    centre = matcher.match_batch(image, prepared)[0, :2].numpy()
    return centre, time.perf_counter() - start


def explained_pairs(matcher, pairs: list[ImagePair], iou: np.ndarray, path: Path, n_rows: int = 6) -> None:
    """PNG of an NCC matcher's ``explain`` on up to half misses (IoU <= 0.5 in ``iou``, per pair), the
    rest hits: per pair, the frm1 picture with the template's box and the look-alikes cut out of it, and the
    frm2 image with the matched box, the part that scored it, the true box's centre circled and the best
    score near it (``viz.save_match_explanations``)."""

    hits = iou > 0.5
    rows = [_explained_row(matcher, pairs[index], iou[index])
            for index in tqdm(example_rows(hits, n_rows), desc=f"explaining {matcher.name}", unit="pair", leave=False)]
    save_match_explanations(path, rows, title=matcher.name)


def _explained_row(matcher, pair: ImagePair, iou: float) -> dict:
    """One row of ``explained_pairs`` (``viz.save_match_explanations``' fields); the prepared template dies
    on return, as in ``_timed_match``."""
    x, y, w, h = pair.true_box
    centre = (x + w / 2, y + h / 2)
    explanation = matcher.explain(torch.from_numpy(pair.search_image)[None], _prepared_template(matcher, pair),
                                  target_px=centre)
    return dict(goal_image=pair.template_image, template_box=pair.cut_box(), image=pair.search_image,
                explanation=explanation, true_px=centre,
                label=f"{pair.name}: IoU {iou:.2f}, {'hit' if iou > 0.5 else 'miss'},")


def success_plot(curves: dict[str, list[float]], path: Path, n_pairs: int) -> None:
    """PNG of each method's success rate against the IoU threshold, its AUC in the legend."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, ax = plt.subplots(figsize=(5, 4))
    for name, curve in curves.items():
        ax.plot(IOU_THRESHOLDS, curve, marker=".", label=f"{name} (AUC {np.mean(curve):.3f})")
    ax.set_xlabel("IoU threshold")
    ax.set_ylabel("success rate")
    ax.set_title(f"real image pairs ({n_pairs})", fontsize=9)
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    figure.tight_layout()
    figure.savefig(path, dpi=100)
    plt.close(figure)
