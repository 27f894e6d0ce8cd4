"""Normalised cross-correlation (paper Eq. 1) of feature maps, and its sub-cell peak.

Both work on any (B, C, H, W) maps: deep features (one cell = ``stride`` input pixels) or raw
pixels (one cell = one pixel). Positions here are in map cells; converting to image pixels is the
caller's job.
"""

import copy
import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F

from pipeline.perception.threads import one_thread

FLAT_WINDOW_EPS = 1e-6
"""A window whose centred energy is below this fraction of the template's gets a score near 0."""


@one_thread()
def integral_image(x: torch.Tensor) -> torch.Tensor:
    """float64 summed-area table of x (..., H, W) -> (..., H+1, W+1), zero first row and column.

    Padded first and summed in place: 2.5x faster on CPU than padding the cumulative sums."""
    return F.pad(x, (1, 0, 1, 0)).double().cumsum_(-1).cumsum_(-2)


def window_sum(integral: torch.Tensor, h: int, w: int) -> torch.Tensor:
    """Sums over every h x w window from a summed-area table (..., H+1, W+1) -> (..., H-h+1, W-w+1)."""
    columns = integral[..., w:] - integral[..., :-w]  # sums over w columns, (..., H+1, W-w+1)
    return columns[..., h:, :] - columns[..., :-h, :]


def box_sum(x: torch.Tensor, h: int, w: int) -> torch.Tensor:
    """Sum of x (B, H, W) over every h x w window -> (B, H-h+1, W-w+1), via a float64 integral image."""
    return window_sum(integral_image(x), h, w)


def ncc_map(features: torch.Tensor, template: torch.Tensor) -> torch.Tensor:
    """NCC of each template with every window of its map (Eq. 1), channels summed.

    features: (B, C, H, W); template: (B, C, h, w). Returns (B, H-h+1, W-w+1); entry (b, p, q)
    compares template b with the window whose top-left cell is (p, q). Means are taken per channel
    over the window (as cv2's TM_CCOEFF_NORMED does for colour images).

    With a zero-mean template the numerator is a plain cross-correlation (what a grouped conv2d
    with the templates as kernels computes); it and the per-channel window sums of the
    denominator come from one FFT of the features, O(HW log HW) per channel instead of O(HW hw)
    (a 16x16 conv2d or box filter on a 128x128 map is ~20x slower on CPU). The window energy's
    sum of squares uses a float64 integral image, so flat windows do not cancel into noise.
    """
    height, width = features.shape[-2:]
    h, w = template.shape[-2:]
    size = (height, width)
    features = features.float() - features.float().mean((2, 3), keepdim=True)  # NCC ignores per-channel offsets
    centred_template = template.float() - template.float().mean((2, 3), keepdim=True)
    template_energy = centred_template.square().sum((1, 2, 3)).double()[:, None, None]  # (B, 1, 1)

    def valid(spectrum: torch.Tensor) -> torch.Tensor:  # correlation spectrum -> windows inside the map
        return torch.fft.irfft2(spectrum, s=size)[..., :height - h + 1, :width - w + 1]

    feature_spectrum = torch.fft.rfft2(features, s=size)
    numerator = valid((feature_spectrum * torch.fft.rfft2(centred_template, s=size).conj()).sum(1))
    window_sums = valid(feature_spectrum * torch.fft.rfft2(features.new_ones(h, w), s=size).conj())
    window_energy = box_sum(features.square().sum(1), h, w) - window_sums.double().square().sum(1) / (h * w)
    floor = FLAT_WINDOW_EPS * template_energy
    return (numerator / torch.sqrt(window_energy.clamp_min(0).maximum(floor) * template_energy)).float()


@one_thread()
def refined_peak(scores: torch.Tensor, valid: tuple[torch.Tensor, torch.Tensor] | None = None
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Peak of each (B, H, W) score map with sub-cell refinement: (row, col, score), each (B,).

    A parabola through the peak and its two neighbours, per axis, moves the peak by at most half a
    cell; on the map border that axis stays on the integer cell. Rows and cols are float cells.
    valid: per map, its rows and cols (B,) each, for maps of different sizes stacked in one tensor
    (``stacked_maps``: the cells past them are -inf); None: every map fills (H, W)."""
    batch, height, width = scores.shape
    flat_index = scores.reshape(batch, -1).argmax(1)
    row, col = flat_index // width, flat_index % width
    index = torch.arange(batch, device=scores.device)
    peak = scores[index, row, col]
    rows, cols = (height, width) if valid is None else valid

    def offset(before: torch.Tensor, after: torch.Tensor, inside: torch.Tensor) -> torch.Tensor:
        curvature = before - 2 * peak + after
        shift = torch.where(curvature < 0, 0.5 * (before - after) / curvature.clamp(max=-1e-12), 0.0)
        return torch.where(inside, shift.clamp(-0.5, 0.5), 0.0)

    row_inside = (row > 0) & (row < rows - 1)
    col_inside = (col > 0) & (col < cols - 1)
    up = scores[index, (row - 1).clamp(min=0), col]
    down = scores[index, (row + 1).clamp(max=height - 1), col]
    left = scores[index, row, (col - 1).clamp(min=0)]
    right = scores[index, row, (col + 1).clamp(max=width - 1)]
    return row + offset(up, down, row_inside), col + offset(left, right, col_inside), peak


def stacked_maps(maps: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """S score maps (B, H_s, W_s) -> (B, S, max H_s, max W_s), -inf past each map, and each map's
    rows and cols (S,), so that peaks and local maxima of all of them are found in one pass."""
    rows = torch.tensor([m.shape[-2] for m in maps], device=maps[0].device)
    cols = torch.tensor([m.shape[-1] for m in maps], device=maps[0].device)
    stacked = maps[0].new_full((maps[0].shape[0], len(maps), int(rows.max()), int(cols.max())), -math.inf)
    for s, scores in enumerate(maps):
        stacked[:, s, :scores.shape[-2], :scores.shape[-1]] = scores
    return stacked, rows, cols


CENTRINGS = ("window", "image")
"""How ``FeatureMapNCC`` centres each channel: ``"window"`` subtracts the mean over each window
(Eq. 1, as ``ncc_map`` and cv2's TM_CCOEFF_NORMED); ``"image"`` subtracts the channel's mean over
the whole image map, from both the window and the template, so a window whose channel is more (or
less) active than the template's also scores lower (a centred cosine similarity)."""


class TemplateSpectra:
    """Templates ready for ``FeatureMapNCC``, at one or more sizes (the scales of one template
    batch): their FFTs per map size, computed on first use and kept (templates are fixed over an
    episode, the map size too) and laid out so that one image is compared with every size in one
    batched matrix product; and their energies.

    templates: (B, C, h, w) or a sequence of (B, C, h_s, w_s), the same B and C. ``"window"``
    centring keeps the templates minus their own channel means; ``"image"`` keeps them raw with
    their channel sums, the centring by the image's means being applied per image."""

    def __init__(self, templates: torch.Tensor | Sequence[torch.Tensor], centring: str = "window"):
        if centring not in CENTRINGS:
            raise ValueError(f"centring must be one of {CENTRINGS}, got {centring!r}")
        templates = [t.float() for t in ([templates] if isinstance(templates, torch.Tensor) else templates)]
        self.centring = centring
        self.count = templates[0].shape[0]
        self.shapes = [tuple(t.shape[-2:]) for t in templates]
        if centring == "window":
            self.values = [t - t.mean((2, 3), keepdim=True) for t in templates]
        else:
            self.values = templates
            self.channel_sums = [t.sum((2, 3)).double() for t in templates]  # (B, C) per size
        self.square_sums = [v.square().sum((1, 2, 3)).double() for v in self.values]  # (B,) per size
        self._spectra: dict[tuple[int, int], torch.Tensor] = {}

    def conjugate_spectra(self, size: tuple[int, int]) -> torch.Tensor:
        """Complex conjugates of the rfft2 of the zero-padded templates at map size (H, W), frequency
        first: (H * (W // 2 + 1), B, sizes, C) contiguous, so each frequency's templates are one
        (sizes, C) matrix. A channel-summed elementwise product instead wrote a (sizes, B, C, H, W // 2 + 1)
        temporary per image: freshly allocated memory at 2-3 GB/s here, 1.6x slower per match."""
        if size not in self._spectra:  # filled one size at a time: the whole spectra once in memory, not thrice
            channels = self.values[0].shape[1]
            spectra = torch.empty(size[0], size[1] // 2 + 1, self.count, len(self.values), channels,
                                  dtype=torch.complex64, device=self.values[0].device)
            for k, v in enumerate(self.values):
                spectra[:, :, :, k] = torch.fft.rfft2(v, s=size).conj().permute(2, 3, 0, 1)
            self._spectra[size] = spectra.view(-1, self.count, len(self.values), channels)
        return self._spectra[size]


class FeatureMapNCC:
    """NCC of any number of templates against one batch of feature maps (B, C, H, W), channels summed.

    With ``"window"`` centring the same quantity as ``ncc_map`` (Eq. 1), organised so that the map's
    FFT and its summed-area tables are computed once per image and shared by every template size:
    the numerators of all sizes are one batched matrix product of spectra (per frequency, templates x
    channels times channels x images) and one batched inverse FFT, the window sums and energies are
    four look-ups per size in the summed-area tables (float64: in float32 a 640x360 map's corner sums
    lose the window sums of small templates, and flat windows cancel into noise).
    ``"image"`` centring (see ``CENTRINGS``) needs only single-channel tables: with the map centred
    by its channel means mu, sum (x - mu)(t - mu) = x~ * t - sum_c mu_c (window sum of x~_c)."""

    def __init__(self, features: torch.Tensor, centring: str = "window"):
        if centring not in CENTRINGS:
            raise ValueError(f"centring must be one of {CENTRINGS}, got {centring!r}")
        self.size, self.centring = tuple(features.shape[-2:]), centring
        features = features.float().contiguous()  # a cropped channels-last map is 5x slower to reduce
        self.mean = features.mean((2, 3), keepdim=True)
        features = features - self.mean
        spectrum = torch.fft.rfft2(features)  # (B, C, H, W')
        self.spectrum = spectrum.permute(2, 3, 0, 1).reshape(-1, *spectrum.shape[:2]).contiguous()  # (H W', B, C)
        self.energy_integral = integral_image(features.square().sum(1))  # (B, H+1, W+1)
        if centring == "window":
            self.channel_integral = integral_image(features)  # (B, C, H+1, W+1)
        else:
            self.mean_weighted_integral = integral_image((features * self.mean).sum(1))  # (B, H+1, W+1)
        self._windows: dict[tuple[int, int], tuple[torch.Tensor, torch.Tensor | None]] = {}

    @property
    def count(self) -> int:
        return self.mean.shape[0]

    def select(self, index: int) -> "FeatureMapNCC":
        """The map of image ``index`` alone, as a batch of one (its tensors are views of these)."""
        single = copy.copy(self)
        for name in ("mean", "energy_integral", "channel_integral", "mean_weighted_integral"):
            if hasattr(self, name):
                setattr(single, name, getattr(self, name)[index:index + 1])
        single.spectrum = self.spectrum[:, index:index + 1]
        single._windows = {}
        return single

    def scores(self, templates: TemplateSpectra, all_pairs: bool = False) -> list[torch.Tensor]:
        """Per template size, the (B, H-h+1, W-w+1) NCC: template b with map b, or a batch of one
        template with every map. ``all_pairs``: every template with every map, (T * B, H-h+1, W-w+1),
        template-major (entry t * B + b)."""
        if templates.centring != self.centring:
            raise ValueError(f"templates prepared for {templates.centring!r} centring, map for {self.centring!r}")
        paired = templates.count > 1 and not all_pairs  # template b with map b; else every template with every map
        if paired and templates.count != self.count:
            raise ValueError(f"{templates.count} templates cannot be paired with {self.count} maps")
        correlations = torch.fft.irfft2(self._products(templates, paired), s=self.size)  # (sizes, pairs, H, W)
        return self._normalised(correlations, templates, paired)

    @one_thread()
    def _normalised(self, correlations: torch.Tensor, templates: TemplateSpectra, paired: bool) -> list[torch.Tensor]:
        """``scores`` from the correlations (sizes, pairs, H, W)."""
        height, width = self.size
        per_map = correlations.shape[1] // self.count  # templates compared with each map
        mean = self.mean.double()[:, :, 0, 0]  # (B, C)
        scores = []
        for k, (h, w) in enumerate(templates.shapes):
            window_energy, correction = self._window_terms(h, w)  # (B, ...): broadcast over the templates
            numerator = correlations[k, :, :height - h + 1, :width - w + 1].reshape(per_map, self.count,
                                                                                    height - h + 1, -1)
            square_sums = templates.square_sums[k] if paired else templates.square_sums[k].view(-1, 1)
            if self.centring == "window":
                template_energy = square_sums
            else:
                numerator = numerator - correction
                channel_sums = templates.channel_sums[k] if paired else templates.channel_sums[k][:, None]
                template_energy = square_sums - 2 * (mean * channel_sums).sum(-1) + h * w * mean.square().sum(1)
            template_energy = template_energy[..., None, None]
            floor = FLAT_WINDOW_EPS * template_energy
            ncc = numerator / torch.sqrt(window_energy.clamp_min(0).maximum(floor) * template_energy)
            scores.append(ncc.float().flatten(0, 1))
        return scores

    def _products(self, templates: TemplateSpectra, paired: bool) -> torch.Tensor:
        """The channel-summed products of the maps' and the templates' spectra, (sizes, pairs, H, W // 2 + 1)
        in the order of ``scores``."""
        spectra = templates.conjugate_spectra(self.size)  # (F, T, sizes, C)
        frequencies, count, sizes, channels = spectra.shape
        if paired:  # template b with map b: one product per (f, b)
            products = torch.bmm(spectra.view(-1, sizes, channels), self.spectrum.reshape(-1, channels, 1))
            products = products.view(frequencies, count, sizes).permute(2, 1, 0)  # (sizes, B, F)
        else:  # every template with every map: per frequency (T sizes, C) x (C, B)
            products = torch.bmm(spectra.view(frequencies, -1, channels), self.spectrum.transpose(1, 2))
            products = products.view(frequencies, count, sizes, self.count).permute(2, 1, 3, 0)  # (sizes, T, B, F)
        return products.reshape(sizes, -1, self.size[0], self.size[1] // 2 + 1)

    def _window_terms(self, h: int, w: int) -> tuple[torch.Tensor, torch.Tensor | None]:
        """For every h x w window (cells): its centred energy (B, H-h+1, W-w+1) and, with ``"image"``
        centring, the window sum of sum_c mu_c x~_c that the numerator subtracts (None otherwise). Kept
        per shape: template halves share shapes, and a template's look-alikes have its own."""
        if (h, w) not in self._windows:
            energy = window_sum(self.energy_integral, h, w)
            if self.centring == "window":
                self._windows[h, w] = energy - window_sum(self.channel_integral, h, w).square().sum(1) / (h * w), None
            else:
                self._windows[h, w] = energy, window_sum(self.mean_weighted_integral, h, w)
        return self._windows[h, w]
