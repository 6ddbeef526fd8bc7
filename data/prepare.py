"""Pair preparation: a 7-Scenes-layout folder -> 2D3D-MATR metadata.

Input (real 7-Scenes, or ``m23d data synth`` output)::

    RAW/<scene>/seq-XX/frame-NNNNNN.{color.png,depth.png,pose.txt}   pose = camera-to-world 4x4
                                                  (colour may be .color.jpg instead; copied as is)
    RAW/<scene>/TrainSplit.txt, TestSplit.txt                        "sequence1" ... lines
    RAW/<scene>/camera-intrinsics.txt (or RAW/camera-intrinsics.txt)  3x3 K (or fx fy cx cy) of the colour
                                                  images and of the depth registered to them (raw 7-Scenes'
                                                  depth is not: ``m23d data real`` warps it into the photos' camera)

Output::

    OUT/metadata/{train,val,test}.pkl       2D3D-MATR metadata (paths relative to OUT)
    OUT/metadata/prepare-report.json        counts, overlap histograms, skipped frames
    OUT/<scene>/camera-intrinsics.txt
    OUT/<scene>/seq-XX/fragment-BBB.npy     (N, 3) float32 fused fragment of block BBB
    OUT/<scene>/seq-XX/frame-NNNNNN.{color,depth}.png   copies of the paired images

**Fragments.** A sequence's frames are cut into blocks of ``frames_per_fragment``
consecutive frame numbers (block b = frames b*F ... b*F+F-1; a trailing partial
block is dropped). A block's frames are back-projected (pixels with
0 < z <= max_depth), moved into the fragment frame and voxel-downsampled
(the centroid of each voxel ``floor(p / voxel)``, accumulated frame by frame; the
same result as the runtime's ``m23d_infer.preprocess.pyramid.voxel_downsample`` on all
the points, so re-voxelising the fragment at the same voxel leaves it unchanged). With ``fusion="tsdf"`` the frames
are integrated into a truncated signed distance volume instead (1 cm cells, Open3D) and its zero surface is
voxel-downsampled the same way: one surface where noisy or slightly misposed frames leave a thick shell of
centroids, as 3DMatch-style fragments are made. **The fragment frame is the camera
frame of the block's first frame with a valid pose** (x right, y down, z forward, m).

**Images.** One per block: frame ``b*F + image_offset`` (default F // 2, the
middle of the block), if its colour, depth and pose are readable (or several:
``prepare(..., image_offsets=...)``).

**Overlap** (of image i with fragment f). Let V_i be the pixels (u, v) of image i
with u and v even (every 2nd pixel in each direction, ``overlap_pixel_stride``) and
valid depth 0 < z <= max_depth (6 m), back-projected with the image's own depth
and intrinsics, ``X = z K^-1 [u, v, 1]^T``, and moved into the fragment frame with
the ground-truth poses. Then::

    overlap(i, f) = |{ X in V_i : min_{q in fragment f} ||X - q|| < 3.75 cm }| / |V_i|

i.e. the fraction of the image's (sampled) valid-depth pixels whose 3-D point lies within
3.75 cm (``overlap_radius``) of a point of the (voxel-downsampled) fragment.
It is 0 when the image has no valid depth.

**Pairs.** Every (fragment, image) combination of the same sequence is a
candidate; it is kept when ``overlap >= min_overlap``. ``cloud_to_image`` is the
ground-truth ``T_cam_from_cloud = inv(T_world_from_image_cam) @ T_world_from_fragment``.
Splits: by sequence from TrainSplit/TestSplit (train / test), or by scene with
``scene_splits`` (e.g. train / val / test, used by synth-v1).

Bad input: a folder not in the layout raises DataError naming the file it
expected; a frame whose depth (or pose) is missing or unreadable is skipped and
reported, never a crash mid-run; every output file is written under a temporary
name and renamed, and the metadata pickles last, so an interrupted run never
leaves a metadata file that refers to missing files.
"""

from __future__ import annotations

import json
import re
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from m23d_infer.config import MatcherConfig
from m23d_infer.dataset import (
    INTRINSICS_FILE,
    atomic_save_npy,
    atomic_write_bytes,
    read_color,
    read_depth,
    read_intrinsics,
    read_pose,
    write_metadata,
)
from m23d_infer.errors import DataError, InputFileError
from m23d_infer.metrics import backproject_pixels
from m23d_infer.progress import progress_bar

_DEFAULTS = MatcherConfig()
#: ``PrepareConfig.fusion`` values.
FUSIONS = ("voxel", "tsdf")
#: The TSDF's truncation distance in cells (Open3D's default multiplier) ...
TSDF_TRUNCATION_CELLS = 8.0
#: ... and its hash map: blocks of TSDF_BLOCK_CELLS^3 cells, room for TSDF_BLOCKS of them to start with.
TSDF_BLOCK_CELLS = 8
TSDF_BLOCKS = 20000
#: A surface cell is kept when at least this many frames saw it (all of them in a shorter block); Open3D's own
#: default keeps the cells of weight > 3, the same for blocks of 4 frames or more.
TSDF_MIN_WEIGHT = 4
_SEQ_RE = re.compile(r"^(?:sequence|seq-?)(\d+)$", re.IGNORECASE)
_FRAME_RE = re.compile(r"^frame-(\d+)\.pose\.txt$")


@dataclass(frozen=True)
class PrepareConfig:
    """Pair-preparation settings (the CLI options of ``m23d data prepare``)."""

    frames_per_fragment: int = 25  # consecutive depth frames fused into one fragment
    image_offset: int | None = None  # frame of a block used as its image; None = frames_per_fragment // 2
    min_overlap: float = 0.3  # keep pairs with overlap >= this (published: 0.3 RGB-D Scenes v2, 0.5 7-Scenes)
    voxel_size: float = _DEFAULTS.points.voxel_size  # fragment voxel (m), the matcher's stage-0 voxel
    overlap_radius: float = 0.0375  # m, a pixel's point "is covered" by a fragment point closer than this
    overlap_pixel_stride: int = 2  # overlap counts the pixels whose u and v are multiples of this
    max_depth: float = _DEFAULTS.patches.max_depth  # m, depth beyond this is ignored (fusion and overlap)
    min_fragment_frames: int = 1  # a block with fewer readable frames gives no fragment
    min_fragment_points: int = 50  # a fragment with fewer points is dropped
    # how a block's depth frames become one cloud: "voxel" (the centroid of all back-projected points per voxel) or
    # "tsdf" (a truncated signed distance volume of tsdf_voxel cells, its zero surface then voxelised: one
    # surface where noisy or misposed frames would leave several, as 3DMatch-style fragments are made)
    fusion: str = "voxel"
    tsdf_voxel: float = 0.01  # m, the TSDF cell; its truncation is TSDF_TRUNCATION_CELLS cells

    def offset(self) -> int:
        return self.frames_per_fragment // 2 if self.image_offset is None else self.image_offset

    def check(self) -> None:
        if self.frames_per_fragment < 1:
            raise DataError("--frames-per-fragment must be >= 1")
        if not 0 <= self.offset() < self.frames_per_fragment:
            raise DataError(f"image_offset must be in [0, {self.frames_per_fragment - 1}]")
        if not 0.0 <= self.min_overlap <= 1.0:
            raise DataError(f"--min-overlap must be in [0, 1], got {self.min_overlap}")
        if not self.voxel_size > 0 or not self.overlap_radius > 0:
            raise DataError("--voxel and the overlap radius must be > 0")
        if self.fusion not in FUSIONS:
            raise DataError(f"--fusion must be one of {', '.join(FUSIONS)}, got {self.fusion!r}")
        if not self.tsdf_voxel > 0:
            raise DataError(f"the TSDF voxel must be > 0, got {self.tsdf_voxel}")


# --------------------------------------------------------------------------- the raw layout
@dataclass
class RawSequence:
    scene: str
    name: str  # "seq-01"
    path: Path
    frames: list[int]  # frame numbers that have a pose file, sorted
    split: str


@dataclass
class RawScene:
    name: str
    path: Path
    K: np.ndarray
    sequences: list[RawSequence]


def _frame_path(seq: RawSequence, frame: int, kind: str) -> Path:
    return seq.path / f"frame-{frame:06d}.{kind}"


def _color_kind(seq: RawSequence, frame: int) -> str:
    """The frame's colour file: ``color.png``, else ``color.jpg`` (real 7-Scenes / TUM copies ship JPEG)."""
    if not _frame_path(seq, frame, "color.png").is_file() and _frame_path(seq, frame, "color.jpg").is_file():
        return "color.jpg"
    return "color.png"


def _split_sequences(scene_dir: Path, fname: str) -> list[str]:
    f = scene_dir / fname
    if not f.is_file():
        return []
    names = []
    for line in f.read_text().split():
        m = _SEQ_RE.match(line.strip())
        if not m:
            raise DataError(f"{f}: cannot parse {line!r} (expected lines like 'sequence1' or 'seq-01')")
        names.append(f"seq-{int(m.group(1)):02d}")
    return names


def scan_raw(raw: str | Path, scene_splits: dict[str, str] | None = None) -> list[RawScene]:
    """Read a 7-Scenes-layout folder's structure (not the images).

    Args:
        raw: the folder.
        scene_splits: optional scene name -> split name; when given, every sequence of
            a listed scene goes to that split and unlisted scenes are ignored. Otherwise
            TrainSplit.txt -> "train" and TestSplit.txt -> "test".

    Raises:
        DataError: naming the file that was expected and is missing.
    """
    raw = Path(raw)
    if not raw.is_dir():
        raise DataError(
            f"{raw} is not a folder (expected a 7-Scenes layout: {raw}/<scene>/seq-01/frame-000000.pose.txt)"
        )
    scene_dirs = sorted(p for p in raw.iterdir() if p.is_dir() and not p.name.startswith(".") and any(p.glob("seq-*")))
    if not scene_dirs:
        raise DataError(
            f"no scene found in {raw}: expected {raw}/<scene>/seq-01/frame-000000.pose.txt (7-Scenes layout)"
        )
    if scene_splits is not None:
        unknown = sorted(set(scene_splits) - {p.name for p in scene_dirs})
        if unknown:
            raise DataError(
                f"scene split names scenes not in {raw}: {unknown[:5]} (expected {raw}/{unknown[0]}/seq-01/...)"
            )
        scene_dirs = [p for p in scene_dirs if p.name in scene_splits]
    scenes = []
    for sd in scene_dirs:
        kf = sd / INTRINSICS_FILE
        if not kf.is_file():
            kf = raw / INTRINSICS_FILE
        if not kf.is_file():
            raise DataError(
                f"expected {sd / INTRINSICS_FILE} (3x3 K or 'fx fy cx cy', there or in {raw / INTRINSICS_FILE}; "
                "one K for colour and depth: 7-Scenes' depth (585 585 320 240) is not registered to its photos "
                "(525 525 320 240), `m23d data real` warps it)"
            )
        try:
            K = read_intrinsics(kf)
        except InputFileError as exc:
            raise DataError(str(exc)) from None
        if scene_splits is not None:
            split_of = {p.name: scene_splits[sd.name] for p in sd.glob("seq-*") if p.is_dir()}
        else:
            train, test = _split_sequences(sd, "TrainSplit.txt"), _split_sequences(sd, "TestSplit.txt")
            if not (sd / "TrainSplit.txt").is_file() and not (sd / "TestSplit.txt").is_file():
                raise DataError(f"expected {sd / 'TrainSplit.txt'} (and TestSplit.txt) listing the scene's sequences")
            split_of = {**{n: "train" for n in train}, **{n: "test" for n in test}}
        seqs = []
        for name in sorted(split_of):
            sp = sd / name
            if not sp.is_dir():
                raise DataError(f"{sd.name}'s split files list {name} but {sp} does not exist")
            frames = sorted(int(m.group(1)) for f in sp.iterdir() if (m := _FRAME_RE.match(f.name)))
            if not frames:
                raise DataError(f"expected {sp / 'frame-000000.pose.txt'} (no pose files in {sp})")
            seqs.append(RawSequence(sd.name, name, sp, frames, split_of[name]))
        scenes.append(RawScene(sd.name, sd, K, seqs))
    return scenes


# --------------------------------------------------------------------------- geometry
def fuse_fragment(
    depths: list[np.ndarray], poses: list[np.ndarray], K: np.ndarray, voxel: float, max_depth: float
) -> np.ndarray:
    """Fuse depth frames into one voxel-downsampled cloud in the first pose's camera frame.

    Args:
        depths: list of (H, W) z-depth (m), 0 = none.
        poses: matching list of (4, 4) T_world_from_cam.
        K: (3, 3) intrinsics.
        voxel: voxel edge (m).
        max_depth: ignore depth beyond this (m).

    Returns:
        (N, 3) float32 points in the camera frame of ``poses[0]``: the centroid of all the
        back-projected points in each voxel ``floor(p / voxel)`` -- the same result as
        ``voxel_downsample(concatenated points, voxel)``, accumulated frame by frame.
    """
    T_frag_from_world = np.linalg.inv(poses[0])
    acc = VoxelAccumulator(voxel)
    for d, T in zip(depths, poses):
        pts = backproject_image(d, K, max_depth)
        M = T_frag_from_world @ T
        # M[:3,:3] @ p + t written out: a BLAS (N,3)@(3,3) product is far slower here
        acc.add(pts[:, :1] * M[:3, 0] + pts[:, 1:2] * M[:3, 1] + pts[:, 2:3] * M[:3, 2] + M[:3, 3])
    return acc.result()


def fuse_fragment_tsdf(
    depths: list[np.ndarray], poses: list[np.ndarray], K: np.ndarray, voxel: float, max_depth: float, tsdf_voxel: float
) -> np.ndarray:
    """Fuse depth frames through a truncated signed distance volume (Open3D ``VoxelBlockGrid``) into one cloud.

    Args: as :func:`fuse_fragment`; ``tsdf_voxel`` is the volume's cell (m), its truncation
    ``TSDF_TRUNCATION_CELLS`` cells. A cell counts when ``TSDF_MIN_WEIGHT`` frames (or all of them) saw it.

    Returns:
        (N, 3) float32 points in the camera frame of ``poses[0]``: the volume's zero surface, voxel-downsampled
        at ``voxel`` (so re-voxelising at the same voxel leaves it unchanged, as for :func:`fuse_fragment`).
    """
    import open3d as o3d
    import open3d.core as o3c

    f32 = o3c.float32
    grid = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight", "color"),  # Open3D extracts a surface only from a grid with colour
        attr_dtypes=(f32, f32, f32),
        attr_channels=((1), (1), (3)),
        voxel_size=float(tsdf_voxel),
        block_resolution=TSDF_BLOCK_CELLS,
        block_count=TSDF_BLOCKS,
    )
    Kt = o3c.Tensor(np.ascontiguousarray(K, np.float64))  # o3c.Tensor reads a numpy buffer without its strides
    T_frag_from_world = np.linalg.inv(poses[0])
    for d, T in zip(depths, poses):
        depth_mm = o3d.t.geometry.Image(
            o3c.Tensor(np.ascontiguousarray(np.round(np.nan_to_num(d) * 1000.0), np.uint16))
        )
        grey = o3d.t.geometry.Image(o3c.Tensor(np.zeros(d.shape + (3,), np.uint8)))
        extrinsic = o3c.Tensor(np.ascontiguousarray(np.linalg.inv(T_frag_from_world @ T)))  # fragment -> camera
        blocks = grid.compute_unique_block_coordinates(depth_mm, Kt, extrinsic, 1000.0, float(max_depth))
        grid.integrate(blocks, depth_mm, grey, Kt, Kt, extrinsic, 1000.0, float(max_depth), TSDF_TRUNCATION_CELLS)
    weight = min(TSDF_MIN_WEIGHT, len(depths)) - 0.5  # Open3D keeps the weights above the threshold
    pts = grid.extract_point_cloud(weight_threshold=weight).point.positions.numpy().astype(np.float64)
    acc = VoxelAccumulator(voxel)
    acc.add(pts)
    return acc.result()


class VoxelAccumulator:
    """Exact voxel centroids of points added in batches (grid ``floor(p / voxel)``).

    The output order (voxels sorted x-major, then y, then z) and values match
    ``m23d_infer.preprocess.pyramid.voxel_downsample`` on all the points at once.
    """

    _BITS = 21
    _OFF = 1 << 20

    def __init__(self, voxel: float) -> None:
        if not voxel > 0:
            raise DataError(f"voxel size must be > 0, got {voxel}")
        self.voxel = float(voxel)
        self._keys: list[np.ndarray] = []
        self._sums: list[np.ndarray] = []
        self._counts: list[np.ndarray] = []

    def add(self, points: np.ndarray) -> None:
        pts = np.asarray(points, np.float64).reshape(-1, 3)
        if len(pts) == 0:
            return
        cells = np.floor(pts / self.voxel).astype(np.int64)
        if np.abs(cells).max() >= self._OFF:
            raise DataError(f"points farther than {self._OFF * self.voxel:.0f} m from the origin cannot be voxelised")
        cells += self._OFF
        key = (cells[:, 0] << (2 * self._BITS)) | (cells[:, 1] << self._BITS) | cells[:, 2]
        uk, inv, cnt = np.unique(key, return_inverse=True, return_counts=True)
        inv = inv.reshape(-1)
        self._keys.append(uk)
        self._sums.append(np.stack([np.bincount(inv, weights=pts[:, k], minlength=len(uk)) for k in range(3)], axis=1))
        self._counts.append(cnt.astype(np.float64))

    def result(self) -> np.ndarray:
        """(M, 3) float32 voxel centroids."""
        if not self._keys:
            return np.zeros((0, 3), np.float32)
        keys = np.concatenate(self._keys)
        sums = np.concatenate(self._sums)
        counts = np.concatenate(self._counts)
        uk, inv = np.unique(keys, return_inverse=True)
        inv = inv.reshape(-1)
        total = np.bincount(inv, weights=counts, minlength=len(uk))
        out = np.stack([np.bincount(inv, weights=sums[:, k], minlength=len(uk)) for k in range(3)], axis=1)
        return (out / total[:, None]).astype(np.float32)


def backproject_image(depth: np.ndarray, K: np.ndarray, max_depth: float, stride: int = 1) -> np.ndarray:
    """(M, 3) camera-frame points of the pixels (u, v multiples of ``stride``) with 0 < z <= max_depth."""
    d = depth[::stride, ::stride]
    v, u = np.nonzero((d > 0) & (d <= max_depth))
    uv = np.stack([u * stride, v * stride], 1).astype(np.float64)
    return backproject_pixels(uv, d[v, u].astype(np.float64), K)


class FragmentIndex:
    """A fragment's points and a KD-tree over them."""

    def __init__(self, points: np.ndarray, radius: float) -> None:
        from scipy.spatial import cKDTree

        self.points = np.asarray(points, np.float32)
        self.radius = float(radius)
        self.lo = self.points.min(0) - radius
        self.hi = self.points.max(0) + radius
        self._tree = cKDTree(self.points)

    def covered(self, queries: np.ndarray) -> np.ndarray:
        """(Q,) bool: some fragment point lies closer than ``radius`` to the query (fragment frame)."""
        out = np.zeros(len(queries), bool)
        inside = np.all((queries >= self.lo) & (queries <= self.hi), axis=1)  # exact pre-filter
        idx = np.nonzero(inside)[0]
        if len(idx):
            d, _ = self._tree.query(queries[idx], k=1, distance_upper_bound=self.radius)
            out[idx] = d < self.radius
        return out


def compute_overlap(image_points_cam: np.ndarray, T_frag_from_image: np.ndarray, fragment: FragmentIndex) -> float:
    """Overlap of an image with a fragment (see the module docstring).

    Args:
        image_points_cam: (M, 3) back-projected valid-depth pixels of the image, its camera frame (m).
        T_frag_from_image: (4, 4) maps the image's camera frame into the fragment frame.
        fragment: the fragment's index.

    Returns:
        overlap in [0, 1]; 0 when M = 0.
    """
    if len(image_points_cam) == 0:
        return 0.0
    M = T_frag_from_image
    p = image_points_cam
    q = p[:, :1] * M[:3, 0] + p[:, 1:2] * M[:3, 1] + p[:, 2:3] * M[:3, 2] + M[:3, 3]
    return float(np.count_nonzero(fragment.covered(q)) / len(q))


# --------------------------------------------------------------------------- the run
@dataclass
class PrepareReport:
    """What ``prepare`` did (also written to ``OUT/metadata/prepare-report.json``)."""

    config: dict
    pairs: dict[str, int] = field(default_factory=dict)  # split -> number of pairs
    scenes: dict[str, list[str]] = field(default_factory=dict)  # split -> scene names
    fragments: int = 0
    images: int = 0
    candidates: int = 0
    overlap_histogram_candidates: list[int] = field(default_factory=list)  # 10 bins over [0, 1]
    overlap_histogram_pairs: list[int] = field(default_factory=list)
    pose_stats: dict = field(default_factory=dict)  # rotation (deg) / translation (m) of cloud_to_image over the pairs
    skipped: list[dict] = field(default_factory=list)  # {"file": ..., "reason": ...}
    seconds: float = 0.0

    def summary(self) -> str:
        lines = [
            "pairs: " + ", ".join(f"{k} {v}" for k, v in self.pairs.items()),
            f"fragments {self.fragments}, images {self.images}, candidates {self.candidates}, {self.seconds:.1f} s",
        ]
        if self.skipped:
            lines.append(
                f"skipped {len(self.skipped)} frames/blocks, first: {self.skipped[0]['file']} "
                f"({self.skipped[0]['reason']})"
            )
        return "\n".join(lines)


def _safe_read(report: PrepareReport, path: Path, reader, what: str):
    try:
        return reader(path)
    except (InputFileError, DataError, OSError, ValueError) as exc:
        report.skipped.append({"file": str(path), "reason": f"{what}: {exc}"})
        return None


def _valid_pose(T: np.ndarray | None) -> bool:
    return T is not None and np.all(np.isfinite(T)) and abs(np.linalg.det(T[:3, :3]) - 1.0) < 1e-3


def _atomic_copy(src: Path, dst: Path) -> None:
    atomic_write_bytes(dst, src.read_bytes())


def prepare(
    raw: str | Path,
    out: str | Path,
    cfg: PrepareConfig = PrepareConfig(),
    scene_splits: dict[str, str] | None = None,
    progress: bool = True,
    copy_images: bool = True,
    image_offsets: tuple[int, ...] | None = None,
) -> PrepareReport:
    """Fuse fragments, select pairs and write the metadata (see the module docstring).

    Args:
        raw: a 7-Scenes-layout folder.
        out: output data root (created; may be the same as ``raw`` with ``copy_images=False``).
        cfg: settings.
        scene_splits: scene -> split, instead of the per-sequence TrainSplit/TestSplit.
        progress: show a progress bar (blocks).
        copy_images: copy the paired images' colour and depth PNGs into ``out`` so that
            it is self-contained (else the metadata's image paths are relative to ``out``
            only when ``out`` is ``raw``).
        image_offsets: several images per block, at these offsets into the block (default: the one image at
            ``cfg.offset()``); each image is paired with every fragment as usual.

    Returns:
        the :class:`PrepareReport`.
    """
    cfg.check()
    offsets = {cfg.offset()} if image_offsets is None else {int(o) for o in image_offsets}
    if not offsets or not all(0 <= o < cfg.frames_per_fragment for o in offsets):
        raise DataError(f"image offsets must be in [0, {cfg.frames_per_fragment - 1}], got {sorted(offsets)}")
    t0 = time.perf_counter()
    raw, out = Path(raw), Path(out)
    scenes = scan_raw(raw, scene_splits)
    if not copy_images and raw.resolve() != out.resolve():
        raise DataError("copy_images=False needs out == raw (the metadata refers to the images by relative path)")
    report = PrepareReport(config=asdict(cfg))
    entries: dict[str, list[dict]] = {}
    bins = np.linspace(0, 1, 11)
    hist_c = np.zeros(10, np.int64)
    hist_p = np.zeros(10, np.int64)
    F = cfg.frames_per_fragment
    total_blocks = sum((max(s.frames) + 1) // F for sc in scenes for s in sc.sequences)
    with progress_bar(total=total_blocks, desc="prepare", unit="block", enabled=progress) as bar:
        for sc in scenes:
            scene_out = out / sc.name
            wrote_k = False
            for seq in sc.sequences:
                bar.set_postfix_str(f"{sc.name}/{seq.name}")
                entries.setdefault(seq.split, [])
                report.scenes.setdefault(seq.split, [])
                if sc.name not in report.scenes[seq.split]:
                    report.scenes[seq.split].append(sc.name)
                n_blocks = (max(seq.frames) + 1) // F
                if (max(seq.frames) + 1) % F:
                    report.skipped.append(
                        {
                            "file": str(seq.path),
                            "reason": f"trailing {(max(seq.frames) + 1) % F} frames do not fill a block of {F}",
                        }
                    )
                have = set(seq.frames)
                fragments: dict[int, tuple[np.ndarray, FragmentIndex, np.ndarray]] = {}
                images: dict[int, tuple[int, np.ndarray, np.ndarray]] = {}
                for b in range(n_blocks):
                    depths, poses = [], []
                    for fr in range(b * F, b * F + F):
                        if fr not in have:
                            report.skipped.append(
                                {"file": str(_frame_path(seq, fr, "pose.txt")), "reason": "missing frame"}
                            )
                            continue
                        T = _safe_read(report, _frame_path(seq, fr, "pose.txt"), read_pose, "pose")
                        if T is not None and not _valid_pose(T):
                            report.skipped.append(
                                {
                                    "file": str(_frame_path(seq, fr, "pose.txt")),
                                    "reason": "invalid pose (not finite / not rigid)",
                                }
                            )
                            T = None
                        if T is None:
                            continue
                        d = _safe_read(report, _frame_path(seq, fr, "depth.png"), read_depth, "depth")
                        if d is None:
                            continue
                        depths.append(d)
                        poses.append(T)
                        if fr - b * F in offsets:
                            images[fr] = (fr, T, backproject_image(d, sc.K, cfg.max_depth, cfg.overlap_pixel_stride))
                    if len(depths) >= cfg.min_fragment_frames:
                        if cfg.fusion == "tsdf":
                            pts = fuse_fragment_tsdf(depths, poses, sc.K, cfg.voxel_size, cfg.max_depth, cfg.tsdf_voxel)
                        else:
                            pts = fuse_fragment(depths, poses, sc.K, cfg.voxel_size, cfg.max_depth)
                        if len(pts) >= cfg.min_fragment_points:
                            fragments[b] = (pts, FragmentIndex(pts, cfg.overlap_radius), poses[0])
                        else:
                            report.skipped.append(
                                {"file": str(seq.path / f"block {b}"), "reason": f"fragment has {len(pts)} points"}
                            )
                    else:
                        report.skipped.append(
                            {"file": str(seq.path / f"block {b}"), "reason": "no readable depth frame"}
                        )
                    bar.update(1)
                # images need a readable colour file too
                for b in list(images):
                    fr = images[b][0]
                    cpath = _frame_path(seq, fr, _color_kind(seq, fr))
                    if _safe_read(report, cpath, read_color, "colour") is None:
                        del images[b]
                    elif len(images[b][2]) == 0:
                        report.skipped.append(
                            {"file": str(_frame_path(seq, fr, "depth.png")), "reason": "image has no valid depth"}
                        )
                        del images[b]
                report.fragments += len(fragments)
                report.images += len(images)
                used_frag: set[int] = set()
                for b, (pts, index, T_w_frag) in fragments.items():
                    for ib, (fr, T_w_img, img_pts) in images.items():
                        T_frag_from_img = np.linalg.inv(T_w_frag) @ T_w_img
                        ov = compute_overlap(img_pts, T_frag_from_img, index)
                        report.candidates += 1
                        hist_c += np.histogram([ov], bins)[0]
                        if ov < cfg.min_overlap:
                            continue
                        hist_p += np.histogram([ov], bins)[0]
                        rel = f"{sc.name}/{seq.name}"
                        if not wrote_k:
                            atomic_write_bytes(scene_out / INTRINSICS_FILE, _k_text(sc.K))
                            wrote_k = True
                        if copy_images:
                            for kind in (_color_kind(seq, fr), "depth.png"):
                                dst = scene_out / seq.name / f"frame-{fr:06d}.{kind}"
                                if not dst.exists():
                                    _atomic_copy(_frame_path(seq, fr, kind), dst)
                        if b not in used_frag:
                            atomic_save_npy(scene_out / seq.name / f"fragment-{b:03d}.npy", pts.astype(np.float32))
                            used_frag.add(b)
                        entries[seq.split].append(
                            {
                                "scene_name": sc.name,
                                "image_file": f"{rel}/frame-{fr:06d}.{_color_kind(seq, fr)}",
                                "depth_file": f"{rel}/frame-{fr:06d}.depth.png",
                                "cloud_file": f"{rel}/fragment-{b:03d}.npy",
                                "overlap": ov,
                                "cloud_to_image": np.linalg.inv(T_frag_from_img),
                                "sequence": seq.name,
                                "image_frame": fr,
                                "fragment_frames": [b * F, b * F + F - 1],
                            }
                        )
    for split, rows in entries.items():
        write_metadata(out / "metadata" / f"{split}.pkl", rows)
        report.pairs[split] = len(rows)
    all_rows = [r for rows in entries.values() for r in rows]
    if all_rows:
        rot = np.array([_angle_deg(r["cloud_to_image"][:3, :3]) for r in all_rows])
        tr = np.array([np.linalg.norm(r["cloud_to_image"][:3, 3]) for r in all_rows])
        report.pose_stats = {"rotation_deg": _quantiles(rot), "translation_m": _quantiles(tr)}
    report.overlap_histogram_candidates = hist_c.tolist()
    report.overlap_histogram_pairs = hist_p.tolist()
    report.seconds = time.perf_counter() - t0
    atomic_write_bytes(out / "metadata" / "prepare-report.json", (json.dumps(asdict(report), indent=1) + "\n").encode())
    return report


def _angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))


def _quantiles(x: np.ndarray) -> dict:
    return {
        k: round(float(np.percentile(x, q)), 4) for k, q in (("p10", 10), ("median", 50), ("p90", 90), ("max", 100))
    }


def _k_text(K: np.ndarray) -> bytes:
    return "".join(" ".join(f"{v:.9f}" for v in row) + "\n" for row in K).encode()


def remove_tree(path: Path) -> None:
    """rm -r that tolerates a missing path (used by the benchmark build)."""
    shutil.rmtree(path, ignore_errors=True)
