"""A BTF stored as one image per (light, view) pair, named by its angles.

Shared by the UBO2003/ATRIUM zip reader and the UTIA folder reader: both hand
`ImageSetBtf` a list of `NamedImage` (four integer-degree angles + a way to fetch the
encoded bytes). This module owns

- the sampling taken from the names (never a table): distinct light and view
  directions sorted by (theta, phi); when every view has the same set of lights the
  sampling is the product (light index fastest, ``pair = v * n_lights + l``), when
  every view has the same *number* of lights (e.g. the light shifted off the view
  direction at one pair) the pairs are grouped per view the same way, otherwise the
  pairs are sorted by (view, light);
- the consistency checks: theta outside [0, 90], phi outside [0, 360), duplicate
  angle sets, a missing combination in what is clearly meant to be a light x view
  product, images of different sizes;
- lazy decoding: `image(i)` decodes one image (a small LRU keeps recent ones); texel
  reads decode every image once into a ``(H * W, n, 3)`` float32 array, in memory when
  it fits ``cache_bytes`` and otherwise in a temporary memory-mapped file;
- bounded reads: opening reads only each image's header (`NamedImage.read_head`) and
  refuses an image whose stored size (a zip member's declared size, a file's size) is
  more than its header implies (`ImageHeader.encoded_limit`); decoding reads or
  inflates at most that many bytes (`NamedImage.read_bytes`), so a small zip whose
  member inflates to gigabytes stops at a few megabytes.
"""

from __future__ import annotations

import collections
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from ..btf import Btf, BtfMetadata
from ..errors import BtfFormatError
from ..sampling import Sampling, directions_from_degrees
from .images import ImageHeader, check_finite, decode_image, read_image_header

__all__ = ["NamedImage", "ImageSetBtf", "angles_label", "DEFAULT_CACHE_BYTES"]

DEFAULT_CACHE_BYTES = 512 << 20
_GROUP_BYTES = 64 << 20


def angles_label(a: tuple[int, int, int, int]) -> str:
    """The file name part ``tlTTT plPPP tvTTT pvPPP`` of the angles (degrees)."""
    return f"tl{a[0]:03d} pl{a[1]:03d} tv{a[2]:03d} pv{a[3]:03d}"


@dataclass
class NamedImage:
    """One image of an image set."""

    angles: tuple[int, int, int, int]
    """(theta_light, phi_light, theta_view, phi_view) in integer degrees."""
    label: str
    """File path or ``zip!member``, used in messages."""
    read_bytes: Callable[[int], bytes]
    """``read_bytes(limit)``: the encoded image; a `BtfFormatError` naming the image when
    it holds more than ``limit`` bytes (read or inflated no further than limit + 1)."""
    read_head: Callable[[int], bytes]
    """``read_head(n)``: the first n bytes of the encoded image (fewer if it is shorter)."""
    stored_size: int
    """Bytes the image says it holds (a zip member's declared size, a file's size)."""


def check_stored_size(img: NamedImage, head: ImageHeader) -> None:
    """Refuse an image that holds more bytes than its header implies."""
    if img.stored_size > head.encoded_limit:
        raise BtfFormatError(img.label, f"holds {img.stored_size} bytes but its header says "
                                        f"{head.describe()}, which takes at most "
                                        f"{head.encoded_limit} (a decompression bomb or a "
                                        "corrupt file)")


def read_limited(read_chunk: Callable[[int], bytes], limit: int, label: str) -> bytes:
    """Read a stream through ``read_chunk(n)`` (a file's or zip member's ``read``) up to
    its end, refusing it (`BtfFormatError` naming ``label``) past ``limit`` bytes."""
    data = read_chunk(limit + 1)
    if len(data) > limit:
        raise BtfFormatError(label, f"holds more than {limit} bytes, what its header "
                                    "implies (a decompression bomb or a corrupt file)")
    return data


def _check_angles(img: NamedImage, source) -> None:
    tl, pl, tv, pv = img.angles
    for name, theta in (("light", tl), ("view", tv)):
        if not 0 <= theta <= 90:
            raise BtfFormatError(img.label, f"{name} theta {theta} deg is outside [0, 90]: "
                                            "the direction would be below the horizon")
    for name, phi in (("light", pl), ("view", pv)):
        if not 0 <= phi < 360:
            raise BtfFormatError(img.label, f"{name} phi {phi} deg is outside [0, 360): name "
                                            f"the direction with phi {phi % 360} instead")


def _sampling_order(images: list[NamedImage], source) -> tuple[list[int], Sampling]:
    """Order images into a Sampling; return (image index per pair, sampling)."""
    seen: dict[tuple, str] = {}
    for img in images:
        _check_angles(img, source)
        if img.angles in seen:
            raise BtfFormatError(img.label, f"duplicate image for {angles_label(img.angles)}: "
                                            f"{seen[img.angles]} has the same angles")
        seen[img.angles] = img.label
    by_view: dict[tuple, list[int]] = collections.defaultdict(list)
    for i, img in enumerate(images):
        by_view[img.angles[2:]].append(i)
    views = sorted(by_view)
    for v in views:
        by_view[v].sort(key=lambda i: images[i].angles[:2])
    counts = collections.Counter(len(by_view[v]) for v in views)
    common, n_common = counts.most_common(1)[0]
    all_lights = sorted({img.angles[:2] for img in images})
    if len(counts) > 1 and n_common * 2 >= len(views):
        # looks like a light x view product with holes: name what is missing
        ref = collections.Counter(images[i].angles[:2] for v in views for i in by_view[v])
        ref_lights = [l for l, c in ref.items() if c * 2 >= len(views)]
        missing = []
        for v in views:
            have = {images[i].angles[:2] for i in by_view[v]}
            if len(have) < common:
                missing += [(l[0], l[1], v[0], v[1]) for l in sorted(ref_lights) if l not in have]
        extra = [v for v in views if len(by_view[v]) > common]
        if missing:
            shown = ", ".join(angles_label(a) for a in missing[:3])
            raise BtfFormatError(source, f"missing image(s) for {shown}" +
                                 (f" and {len(missing) - 3} more" if len(missing) > 3 else "") +
                                 f": most views have {common} lights, "
                                 f"{len(views)} views x {common} lights expected")
        if extra:
            v = extra[0]
            raise BtfFormatError(source, f"view tv{v[0]:03d} pv{v[1]:03d} has "
                                         f"{len(by_view[v])} images, most views have {common}")
    order = [i for v in views for i in by_view[v]]
    a = np.array([images[i].angles for i in order], dtype=np.float64)  # (n, 4)
    light = directions_from_degrees(a[:, 0], a[:, 1])
    view = directions_from_degrees(a[:, 2], a[:, 3])
    name = "image-set"
    if len(counts) == 1:
        per_view = [tuple(images[i].angles[:2] for i in by_view[v]) for v in views]
        if all(p == per_view[0] for p in per_view) and len(per_view[0]) == len(all_lights):
            ld = directions_from_degrees(*np.array(per_view[0], np.float64).T)
            vd = directions_from_degrees(*np.array(views, np.float64).T)
            return order, Sampling.product(ld, vd, name=name)
    return order, Sampling(light, view, name=name)


class ImageSetBtf(Btf):
    """A lazy `Btf` over named images (see the module docstring)."""

    def __init__(self, source: str | os.PathLike, images: list[NamedImage], variant: str,
                 metadata: BtfMetadata | None = None, cache_bytes: int = DEFAULT_CACHE_BYTES,
                 lru_images: int = 32, check_sizes: bool = True):
        source = Path(source)
        if not images:
            raise BtfFormatError(source, "no images named like tlTTT plPPP tvTTT pvPPP found")
        self.source = source
        order, sampling = _sampling_order(images, source)
        self._images = [images[i] for i in order]  # pair order
        first = self._images[0]
        head = read_image_header(first.read_head, first.label)
        check_stored_size(first, head)
        h, w = head.height, head.width
        # without check_sizes every image may take what the widest layout would
        widest = ImageHeader(h, w, 4, 4).encoded_limit
        self._limits = [head.encoded_limit] + [widest] * (len(self._images) - 1)
        if check_sizes:
            for i, img in enumerate(self._images[1:], 1):
                other = read_image_header(img.read_head, img.label)
                if (other.height, other.width) != (h, w):
                    raise BtfFormatError(img.label, f"image is {other.width} x {other.height} "
                                                    f"pixels but {first.label} is {w} x {h}; all "
                                                    "images of a BTF must have the same size")
                check_stored_size(img, other)
                self._limits[i] = other.encoded_limit
        md = metadata or BtfMetadata()
        md.source = md.source or os.fspath(source)
        md.extra = {**md.extra, "variant": variant, "images": len(self._images)}
        super().__init__(h, w, sampling, md)
        self.variant = variant
        self.cache_bytes = int(cache_bytes)
        self._lru: collections.OrderedDict[int, np.ndarray] = collections.OrderedDict()
        self._lru_images = max(1, int(lru_images))
        self._decoded: np.ndarray | None = None  # (H * W, n, 3) once built
        self._tmpdir: tempfile.TemporaryDirectory | None = None

    def image_label(self, i: int) -> str:
        """The file (or zip member) holding pair ``i``."""
        return self._images[i].label

    def _decode(self, i: int) -> np.ndarray:
        img = self._images[i]
        a = decode_image(img.read_bytes(self._limits[i]), img.label)
        if a.shape[:2] != (self.height, self.width):
            raise BtfFormatError(img.label, f"image is {a.shape[1]} x {a.shape[0]} pixels, "
                                            f"expected {self.width} x {self.height}")
        return check_finite(a, img.label)

    def _read_image(self, i):
        if self._decoded is not None:
            return self._decoded[:, i, :].reshape(self.height, self.width, 3)
        if i in self._lru:
            self._lru.move_to_end(i)
            return self._lru[i]
        a = self._decode(i)
        self._lru[i] = a
        while len(self._lru) > self._lru_images:
            self._lru.popitem(last=False)
        return a

    def decode_all(self, progress: bool = False) -> np.ndarray:
        """Decode every image once into ``(H * W, n, 3)`` float32 (memory or temp memmap)."""
        if self._decoded is not None:
            return self._decoded
        n, hw = len(self.sampling), self.height * self.width
        nbytes = hw * n * 3 * 4
        if nbytes <= self.cache_bytes:
            arr = np.empty((hw, n, 3), np.float32)
        else:
            self._tmpdir = tempfile.TemporaryDirectory(prefix="unibtf-images-")
            arr = np.lib.format.open_memmap(Path(self._tmpdir.name) / "decoded.npy", mode="w+",
                                            dtype=np.float32, shape=(hw, n, 3))
        group = max(1, _GROUP_BYTES // max(1, hw * 12))
        starts = range(0, n, group)
        if progress:
            from tqdm import tqdm

            starts = tqdm(starts, desc=f"decode {self.source.name}", unit="group")
        for g0 in starts:
            g1 = min(n, g0 + group)
            block = np.stack([self._read_image(i).reshape(hw, 3) for i in range(g0, g1)], axis=1)
            arr[:, g0:g1, :] = block
        self._decoded = arr
        self._lru.clear()
        return arr

    def _read_flat(self, flat):
        return self.decode_all()[np.asarray(flat, dtype=np.int64)]

    def close(self):
        """Drop the decoded images and remove the extraction folder."""
        self._decoded = None
        self._lru.clear()
        if self._tmpdir is not None:
            self._tmpdir.cleanup()
            self._tmpdir = None


def describe_image_set(btf: ImageSetBtf) -> dict:
    """Facts for ``unibtf info`` (decodes a handful of images for the value range)."""
    n = len(btf.sampling)
    picks = sorted(set(np.linspace(0, n - 1, min(n, 8)).astype(int).tolist()))
    lo, hi = np.inf, -np.inf
    for i in picks:
        a = btf.image(i)
        lo, hi = min(lo, float(a.min())), max(hi, float(a.max()))
    s = btf.sampling
    return {
        "variant": btf.variant,
        "texels": f"{btf.height} x {btf.width}",
        "sampling": repr(s),
        "product": s.n_lights is not None,
        "images": n,
        "value_range_sampled": [lo, hi],
        "value_range_images": len(picks),
        "first_image": btf.image_label(0),
        "metadata": btf.metadata.to_dict(),
    }
