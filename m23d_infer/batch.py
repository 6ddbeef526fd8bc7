"""Many pairs: manifests, a resumable JSONL results file, and the engine-neutral batch loops.

    from m23d_infer.batch import RegistrarSpec, SequentialEngine, read_manifest, register_batch
    items = read_manifest("frames.csv")
    with SequentialEngine(RegistrarSpec(num_threads=2)) as engine:
        summary = register_batch(items, "results.jsonl", engine)

A *manifest* lists image-cloud pairs: a CSV (with a header row) or a JSONL (one object a line) with the
columns ``image, cloud, intrinsics`` and optional ``id, depth, depth_scale, init_pose``, or a 2D3D-MATR
metadata ``.pkl`` (:mod:`m23d_infer.dataset`). Relative paths are relative to the manifest's folder.

The *results file* gets one JSON line per pair as soon as the pair is done (completion order, not
manifest order): ``id``, the keys of ``m23d register --json`` (:meth:`Registration.to_dict`), ``error``
(None, or ``"TypeName: message"`` of a pair that could not be registered: its other keys are then
placeholders, ``success`` False) and ``warnings``. A rerun skips the ids already there and first
discards a partly written last line (an interrupted write), so a run may be stopped at any time.

An *engine* runs :class:`PairWorker` methods over tasks: :class:`SequentialEngine` in this process, or
``m23d.scale.RayEngine`` on a local Ray instance or a cluster (``pip install 'm23d[scale]'``).
:func:`register_batch` and :func:`evaluate_batch` are the same on both; :func:`evaluate_batch` feeds the
workers' registrations, in split order, to :func:`m23d_infer.evaluate.evaluate` itself, so its metrics
are those of the sequential evaluation bit for bit (same model, seed and thread count).
"""

from __future__ import annotations

import csv
import json
import os
import resource
import socket
import sys
import time
import warnings
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Iterable, Iterator, Protocol, Sequence

import numpy as np

from m23d_infer import errors as _errors
from m23d_infer.errors import DataError, InputFileError, M23DError
from m23d_infer.io.json_values import json_safe

__all__ = [
    "BatchItem",
    "RegistrarSpec",
    "PairWorker",
    "SequentialEngine",
    "BatchSummary",
    "WorkerLost",
    "read_manifest",
    "read_done_ids",
    "JsonlWriter",
    "register_batch",
    "evaluate_batch",
    "MANIFEST_COLUMNS",
]

#: Columns of a CSV/JSONL manifest: the required ones, then the optional ones.
REQUIRED_COLUMNS = ("image", "cloud", "intrinsics")
OPTIONAL_COLUMNS = ("id", "depth", "depth_scale", "init_pose")
MANIFEST_COLUMNS = REQUIRED_COLUMNS + OPTIONAL_COLUMNS
#: The keys of ``m23d register --json`` (Registration.to_dict), every line has them.
REGISTER_KEYS = (
    "success",
    "reason",
    "pose_found",
    "T_cam_from_cloud",
    "num_correspondences",
    "num_inliers",
    "confidence",
    "inlier_coverage",
    "timings",
    "prior_used",
    "prior_points",
    "moved_from_prior_deg",
    "moved_from_prior_m",
    "search_tried",
    "search_best",
    "pose_source",
    "depth_fitness",
    "depth_rmse_m",
    "depth_stability",
    "depth_color_shift_m",
    "color_inliers",
    "color_matches",
    "color_direct_shift_m",
    "pose_agreement_m",
    "cloud_reused",
)


class WorkerLost(M23DError):
    """The worker process running a pair exited (it was retried once on a fresh worker first)."""


# --------------------------------------------------------------------------- manifests
@dataclass(frozen=True)
class BatchItem:
    """One pair of a manifest: file paths (as the workers will open them) and options.

    ``init_pose`` (4x4 nested lists, or None): the pose prior, passed as ``Registrar.register(..., T_init=...)``.
    """

    id: str
    image: str
    cloud: str
    intrinsics: str
    depth: str | None = None
    depth_scale: float = 1000.0
    init_pose: list | None = None


def read_manifest(path: str | os.PathLike, use_depth: bool = True, depth_scale: float = 1000.0) -> list[BatchItem]:
    """The pairs of a CSV / JSONL manifest or a 2D3D-MATR metadata ``.pkl`` (see the module docstring).

    Args:
        path: ``.csv``, ``.jsonl`` / ``.ndjson`` (one object a line), ``.json`` (the same, or one array
            of objects), or ``.pkl``.
        use_depth: pass the depth maps the manifest names (False: register the images alone).
            A ``.pkl`` names one for every pair (``depth_file``).
        depth_scale: depth units per metre where a row gives no ``depth_scale`` (1000 = mm).

    Ids default to the 0-based row number (pair index of a ``.pkl``); give ids yourself if the
    manifest may change between a run and its resumption.

    Raises:
        InputFileError: the manifest is missing or unreadable.
        DataError: a row lacks a required column, has a bad value, or repeats an id.
    """
    path = Path(path)
    if not path.is_file():
        raise InputFileError(f"manifest not found: {path}")
    ext = path.suffix.lower()
    if ext == ".pkl":
        items = _pkl_items(path, use_depth)
    elif ext == ".csv":
        items = [_row_item(path, i, row, use_depth, depth_scale) for i, row in enumerate(_csv_rows(path))]
    elif ext in (".jsonl", ".ndjson", ".json"):
        items = [_row_item(path, i, row, use_depth, depth_scale) for i, row in enumerate(_jsonl_rows(path))]
    else:
        raise InputFileError(
            f"{path}: unknown manifest extension {ext or '(none)'!r}; use .csv, .jsonl or a metadata .pkl"
        )
    seen: set[str] = set()
    for it in items:
        if it.id in seen:
            raise DataError(
                f"{path}: the id {it.id!r} appears twice; ids must be unique (they are how a rerun resumes)"
            )
        seen.add(it.id)
    return items


def _csv_rows(path: Path) -> list[dict]:
    try:
        with open(path, newline="", encoding="utf-8-sig") as f:
            reader = csv.DictReader(f)
            rows = [
                {k.strip(): (v.strip() if isinstance(v, str) else v) for k, v in r.items() if k is not None}
                for r in reader
            ]
            header = [h.strip() for h in reader.fieldnames or []]
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise InputFileError(f"{path}: not a readable CSV ({exc})") from None
    missing = [c for c in REQUIRED_COLUMNS if c not in header]
    if missing:
        raise DataError(f"{path}: the header row lacks the columns {missing} (a manifest has {list(MANIFEST_COLUMNS)})")
    _warn_unknown(path, header)
    return rows


def _jsonl_rows(path: Path) -> list[dict]:
    rows, unknown = [], set()
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise InputFileError(f"{path}: not readable ({exc})") from None
    if path.suffix.lower() == ".json" and "".join(lines).lstrip().startswith("["):  # one JSON array of objects
        try:
            array = json.loads("\n".join(lines))
        except json.JSONDecodeError as exc:
            raise DataError(f"{path}: not valid JSON ({exc.msg}, line {exc.lineno})") from None
        lines = [json.dumps(row) for row in array]
    for n, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError as exc:
            raise DataError(f"{path}: line {n} is not JSON ({exc.msg})") from None
        if not isinstance(row, dict):
            raise DataError(
                f"{path}: line {n} is a JSON {type(row).__name__}, expected an object with {list(REQUIRED_COLUMNS)}"
            )
        unknown |= set(row)
        rows.append(row)
    _warn_unknown(path, unknown)
    return rows


def _warn_unknown(path: Path, columns: Iterable[str]) -> None:
    extra = sorted(set(columns) - set(MANIFEST_COLUMNS))
    if extra:
        warnings.warn(
            f"{path}: ignoring the columns {extra} (a manifest has {list(MANIFEST_COLUMNS)})", UserWarning, stacklevel=3
        )


def _row_item(path: Path, i: int, row: dict, use_depth: bool, depth_scale: float) -> BatchItem:
    where = f"{path}: row {i + 1}"
    for c in REQUIRED_COLUMNS:
        if row.get(c) in (None, ""):
            raise DataError(f"{where} has no {c!r}")
    base = path.resolve().parent

    def resolve(value) -> str:
        return str(base / str(value)) if not os.path.isabs(str(value)) else str(value)

    rid = row.get("id")
    rid = str(i) if rid in (None, "") else str(rid)
    depth = row.get("depth")
    depth = resolve(depth) if use_depth and depth not in (None, "") else None
    scale = row.get("depth_scale")
    try:
        scale = depth_scale if scale in (None, "") else float(scale)
    except (TypeError, ValueError):
        raise DataError(f"{where}: depth_scale must be a number, got {scale!r}") from None
    if not scale > 0:
        raise DataError(f"{where}: depth_scale must be > 0, got {scale!r}")
    pose = _init_pose(row.get("init_pose"), resolve, where)
    return BatchItem(
        id=rid,
        image=resolve(row["image"]),
        cloud=resolve(row["cloud"]),
        intrinsics=resolve(row["intrinsics"]),
        depth=depth,
        depth_scale=scale,
        init_pose=pose,
    )


def _init_pose(value, resolve, where: str) -> list | None:
    """A 4x4 pose from 16 numbers (a list, or a string of numbers) or the path of a 4x4 text file."""
    if value in (None, ""):
        return None
    from m23d_infer.io.readers import read_pose

    numbers = value
    if isinstance(value, str):
        try:
            numbers = [float(v) for v in value.replace(",", " ").replace(";", " ").split()]
        except ValueError:  # not numbers: a file
            try:
                return read_pose(resolve(value)).tolist()
            except InputFileError as exc:
                raise DataError(f"{where}: init_pose: {exc}") from None
    try:
        T = np.asarray(numbers, np.float64).reshape(4, 4)
    except (TypeError, ValueError):
        raise DataError(f"{where}: init_pose must be 16 numbers (a 4x4 T_cam_from_cloud) or a pose file") from None
    R = T[:3, :3]
    if (
        not np.isfinite(T).all()
        or not np.allclose(T[3], [0, 0, 0, 1], atol=1e-6)
        or not np.allclose(R.T @ R, np.eye(3), atol=1e-3)
        or np.linalg.det(R) < 0
    ):
        raise DataError(f"{where}: init_pose is not a rigid 4x4 transform (rotation, translation, last row 0 0 0 1)")
    return T.tolist()


def _pkl_items(path: Path, use_depth: bool) -> list[BatchItem]:
    from m23d_infer.dataset import INTRINSICS_FILE, metadata_root, read_metadata

    root = metadata_root(path)
    return [
        BatchItem(
            id=str(i),
            image=str(root / e["image_file"]),
            cloud=str(root / e["cloud_file"]),
            intrinsics=str(root / e["scene_name"] / INTRINSICS_FILE),
            depth=str(root / e["depth_file"]) if use_depth else None,
        )
        for i, e in enumerate(read_metadata(path))
    ]


# --------------------------------------------------------------------------- the results file
def read_done_ids(path: str | os.PathLike) -> set[str]:
    """Ids already in a results file; a partly written last line (no newline) is cut off the file first.

    Raises:
        DataError: a complete line is not a JSON object with an ``id`` (not an m23d results file?).
    """
    path = Path(path)
    if not path.exists():
        return set()
    if path.is_dir():
        raise InputFileError(f"{path} is a folder; pass a file name for the results")
    data = path.read_bytes()
    end = data.rfind(b"\n") + 1  # bytes up to the last complete line
    if end < len(data):
        with open(path, "r+b") as f:  # an interrupted write: discard it, the pair runs again
            f.truncate(end)
    done: set[str] = set()
    for n, line in enumerate(data[:end].split(b"\n"), 1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except (json.JSONDecodeError, UnicodeDecodeError):
            rec = None
        if not isinstance(rec, dict) or "id" not in rec:
            raise DataError(
                f"{path}: line {n} is not a result line (a JSON object with an 'id'); "
                "is this an m23d register-batch results file?"
            )
        done.add(str(rec["id"]))
    return done


class JsonlWriter:
    """Appends one JSON line per record, each with a single unbuffered write (NaN/inf become null).

    Holds an exclusive lock on the file while open (POSIX), so that a second run on the same results file
    is refused instead of writing the same pairs again.
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.path, "ab", buffering=0)
        try:
            import fcntl
        except ImportError:  # Windows: no lock
            return
        try:
            fcntl.flock(self._f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self._f.close()
            raise InputFileError(
                f"{self.path} is being written by another run; wait for it or pick another output"
            ) from None

    def write(self, record: dict) -> None:
        data = memoryview((json.dumps(json_safe(record), allow_nan=False) + "\n").encode())
        while data:
            data = data[self._f.write(data) :]

    def close(self) -> None:
        if not self._f.closed:
            try:
                os.fsync(self._f.fileno())
            except OSError:
                pass
            self._f.close()

    def __enter__(self) -> "JsonlWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def error_record(item_id: str, exc: BaseException) -> dict:
    """The line of a pair that could not be registered: ``error`` set, the register keys as placeholders (None
    where a failed registration has no value)."""
    message = f"{type(exc).__name__}: {exc}"
    record = {"id": item_id, **dict.fromkeys(REGISTER_KEYS)}
    record.update(success=False, reason=message, pose_found=False, num_correspondences=0, num_inliers=0)
    record.update(confidence=0.0, inlier_coverage=0.0, timings={}, prior_used=False, error=message, warnings=[])
    return record


# --------------------------------------------------------------------------- workers
@dataclass(frozen=True)
class RegistrarSpec:
    """How every worker builds its :class:`~m23d_infer.registrar.Registrar` (picklable; paths as workers see them)."""

    model: str | None = None
    num_threads: int | None = None
    seed: int = 0
    max_points: int | None = None
    providers: tuple[str, ...] | None = None
    depth_pose: bool = False  # register(..., depth_pose=True): the RGB-D pose of every pair (each needs its depth)
    color_pose: bool = False  # register(..., cloud_colors=C, color_pose=True): each pair's cloud must carry colours
    cloud_colors: bool = False  # pass each eval pair's cloud colours without color_pose too (depth_pose's coloured ICP)

    def build(self):
        from m23d_infer.registrar import DEFAULT_MAX_POINTS, Registrar

        return Registrar(
            model=self.model,
            providers=self.providers,
            num_threads=self.num_threads,
            seed=self.seed,
            max_points=DEFAULT_MAX_POINTS if self.max_points is None else self.max_points,
        )

    def register_options(self) -> dict:
        """The keyword arguments every ``Registrar.register`` call of a worker adds (``depth_pose``, ``color_pose``;
        the colours themselves are the pair's)."""
        return {
            **({"depth_pose": True} if self.depth_pose else {}),
            **({"color_pose": True} if self.color_pose else {}),
        }

    def with_threads(self, num_threads: int | None) -> "RegistrarSpec":
        return replace(self, num_threads=num_threads)


def load_item(item: BatchItem):
    """(image, cloud, K, depth or None) of a manifest pair, checked as ``m23d register`` checks them."""
    from m23d_infer.errors import IntrinsicsError
    from m23d_infer.io.readers import read_camera, read_cloud, read_depth, read_image

    img = read_image(item.image)
    pts = read_cloud(item.cloud)
    K, camera_hw = read_camera(item.intrinsics)
    if camera_hw is not None and min(camera_hw) > 0 and tuple(camera_hw) != img.shape[:2]:
        raise IntrinsicsError(
            f"{item.intrinsics} is the camera of a {camera_hw[1]}x{camera_hw[0]} image but {item.image} is "
            f"{img.shape[1]}x{img.shape[0]}; pass the intrinsics of this image's camera at this size"
        )
    dep = read_depth(item.depth, item.depth_scale) if item.depth is not None else None
    return img, pts, K, dep


def _cloud_colors(path, required: bool = True):
    """The colours of a manifest pair's cloud file (``--color-pose``); ConfigError when it has none and they are
    ``required`` (else None: ``--depth-pose`` uses them when the file has them)."""
    from m23d_infer.errors import ConfigError
    from m23d_infer.io.readers import read_cloud_colors

    colors = read_cloud_colors(path)
    if colors is None and required:
        raise ConfigError(f"{path} has no colours, and --color-pose needs them (a PLY with red, green, blue)")
    return colors


class PairWorker:
    """One Registrar (the model loaded once) and the per-pair work of the batch loops.

    Every method returns a picklable value and raises nothing for a bad pair. ``exit_on_ids`` is a test
    hook: the process exits (``os._exit``) when asked to register one of these ids.
    """

    def __init__(self, spec: RegistrarSpec, exit_on_ids: Sequence[str] = ()) -> None:
        self.spec = spec
        self.registrar = spec.build()
        self.exit_on_ids = frozenset(str(i) for i in exit_on_ids)
        self._k_cache: dict = {}
        self.pairs = 0

    def register(self, item: BatchItem) -> dict:
        """The results-file line of one manifest pair."""
        if item.id in self.exit_on_ids:
            sys.stderr.flush()
            os._exit(3)
        self.pairs += 1
        try:
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always", UserWarning)
                img, pts, K, dep = load_item(item)
                options = self.spec.register_options()
                if self.spec.color_pose or self.spec.depth_pose:
                    colors = _cloud_colors(item.cloud, required=self.spec.color_pose)
                    if colors is not None:
                        options["cloud_colors"] = colors
                result = self.registrar.register(img, pts, K, depth=dep, T_init=item.init_pose, **options)
            return {"id": item.id, **result.to_dict(), "error": None, "warnings": [str(w.message) for w in caught]}
        except Exception as exc:  # any failure of one pair is that pair's record, never the end of the run
            return error_record(item.id, exc)

    def eval_pair(self, task: tuple):
        """Register one metadata entry as :func:`m23d_infer.evaluate.evaluate` does: ``(Registration, seconds)``,
        or ``("error", exception type name, message, is an M23DError)``. ``task``: ``(entry, root, use_depth)``
        and optionally an :class:`~m23d_infer.protocols.EvalProtocol`."""
        from m23d_infer.dataset import load_pair
        from m23d_infer.evaluate import protocol_key
        from m23d_infer.protocols import EvalProtocol

        entry, root, use_depth = task[:3]
        protocol = task[3] if len(task) > 3 and task[3] is not None else EvalProtocol()
        self.pairs += 1
        try:
            pair = load_pair(entry, root, self._k_cache)
            case = protocol.apply(pair.cloud, pair.T_cam_from_cloud, protocol_key(pair))
            colors = {"cloud_colors": pair.cloud_colors} if self.spec.color_pose or self.spec.cloud_colors else {}
            t = time.perf_counter()
            reg = self.registrar.register(
                pair.image,
                case.cloud,
                pair.K,
                depth=pair.depth if use_depth or self.spec.depth_pose else None,
                **case.register_kwargs(),
                **self.spec.register_options(),
                **colors,
            )
            return reg, time.perf_counter() - t
        except Exception as exc:
            return ("error", type(exc).__name__, str(exc), isinstance(exc, M23DError))

    def model_record(self) -> dict:
        from m23d_infer.evaluate import model_record

        return model_record(self.registrar)

    def stats(self) -> dict:
        """pid, host, cores it may use, ORT threads, pairs done, and memory (bytes): resident now and the peak."""
        rss = None
        try:
            import psutil

            rss = int(psutil.Process().memory_info().rss)
        except ImportError:
            pass
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        peak = int(peak if sys.platform == "darwin" else peak * 1024)
        try:
            cores = sorted(os.sched_getaffinity(0))
        except AttributeError:
            cores = None
        return {
            "cores": cores,
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "threads": self.spec.num_threads,
            "pairs": self.pairs,
            "rss_bytes": rss,
            "peak_rss_bytes": peak,
        }


# --------------------------------------------------------------------------- engines
class Engine(Protocol):
    """Runs a :class:`PairWorker` method over tasks; ``run`` yields ``(task index, result)`` as they finish
    (a :class:`WorkerLost` instance as the result of a pair whose worker died)."""

    workers: int

    def start(self) -> None: ...

    def run(self, method: str, tasks: Sequence[Any]) -> Iterator[tuple[int, Any]]: ...

    def worker_stats(self) -> list[dict]: ...

    def close(self) -> None: ...


class SequentialEngine:
    """One :class:`PairWorker` in this process, the pairs one after another (no Ray needed)."""

    workers = 1

    def __init__(self, spec: RegistrarSpec) -> None:
        self.spec = spec
        self.worker: PairWorker | None = None

    def start(self) -> None:
        if self.worker is None:
            self.worker = PairWorker(self.spec)

    def run(self, method: str, tasks: Sequence[Any]) -> Iterator[tuple[int, Any]]:
        self.start()
        fn = getattr(self.worker, method)
        for i, task in enumerate(tasks):
            yield i, fn(task)

    def call(self, method: str):
        self.start()
        return getattr(self.worker, method)()

    def worker_stats(self) -> list[dict]:
        return [self.worker.stats()] if self.worker is not None else []

    def describe(self) -> str:
        return f"sequential, {self.spec.num_threads or 'default'} ORT threads"

    def close(self) -> None:
        self.worker = None

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# --------------------------------------------------------------------------- batch registration
@dataclass
class BatchSummary:
    """What a :func:`register_batch` run did: pairs in the manifest, skipped (already in the output),
    registered now (``done``), of which ``failed`` have an ``error`` and ``accepted`` a ``success``."""

    total: int
    skipped: int
    done: int = 0
    failed: int = 0
    accepted: int = 0
    seconds: float = 0.0  # from the first pair submitted to the last one written (workers started)
    startup_seconds: float = 0.0  # starting the engine (Ray, the workers, their models)
    workers: int = 1
    worker_stats: list[dict] = field(default_factory=list)

    @property
    def pairs_per_second(self) -> float:
        return self.done / self.seconds if self.seconds > 0 else float("nan")

    def line(self) -> str:
        rate = (
            f", {self.pairs_per_second:.2f} pairs/s on {self.workers} worker{'s' * (self.workers != 1)}"
            if self.done
            else ""
        )
        skipped = f" ({self.skipped} already done)" if self.skipped else ""
        return (
            f"{self.done} of {self.total} pairs registered{skipped}: {self.accepted} accepted, "
            f"{self.done - self.accepted - self.failed} rejected, {self.failed} failed{rate}"
        )


def register_batch(
    items: Sequence[BatchItem], out: str | os.PathLike, engine, progress: bool = True, on_record=None
) -> BatchSummary:
    """Register the pairs of ``items`` not yet in ``out`` and append their lines to it as they finish.

    Args:
        items: from :func:`read_manifest`.
        out: the JSONL results file (created, or resumed: see :func:`read_done_ids`).
        engine: :class:`SequentialEngine` or ``m23d.scale.RayEngine``; started here when there is work,
            closed by the caller.
        progress: a progress bar on stderr (pairs/s and ETA).
        on_record: optional ``f(record)`` called after each line is written.
    """
    from m23d_infer.dataset import check_writable

    check_writable(out)
    with JsonlWriter(out) as writer:  # locked from here: another run on `out` is refused
        done_ids = read_done_ids(out)
        todo = [it for it in items if it.id not in done_ids]
        summary = BatchSummary(total=len(items), skipped=len(items) - len(todo), workers=getattr(engine, "workers", 1))
        if not todo:
            return summary
        t0 = time.perf_counter()
        engine.start()
        summary.workers = engine.workers
        t1 = time.perf_counter()
        summary.startup_seconds = t1 - t0
        _run_register(todo, engine, writer, summary, t1, progress, on_record)
    summary.worker_stats = engine.worker_stats()
    return summary


def _run_register(todo, engine, writer: JsonlWriter, summary: BatchSummary, t1: float, progress: bool, on_record):
    from m23d_infer.progress import progress_bar

    with progress_bar(total=len(todo), desc="register", unit="pair", enabled=progress) as bar:
        eta = not hasattr(bar, "format_dict")  # tqdm shows its own ETA
        try:
            for i, rec in engine.run("register", todo):
                if isinstance(rec, WorkerLost):
                    rec = error_record(todo[i].id, rec)
                writer.write(rec)
                summary.done += 1
                summary.failed += rec.get("error") is not None
                summary.accepted += bool(rec.get("success"))
                bar.set_postfix_str(_postfix(summary, len(todo), time.perf_counter() - t1, eta))
                bar.update(1)
                if on_record is not None:
                    on_record(rec)
        finally:
            summary.seconds = time.perf_counter() - t1


def _postfix(s: BatchSummary, total: int, elapsed: float, eta: bool) -> str:
    parts = [f"{s.failed} failed"] if s.failed else []
    if eta and 0 < s.done < total:
        left = (total - s.done) * elapsed / s.done
        parts.append(f"ETA {int(left // 60)}m{int(left % 60):02d}s")
    return ", ".join(parts)


# --------------------------------------------------------------------------- batch evaluation
class _OrderedReplay:
    """A registrar for :func:`~m23d_infer.evaluate.evaluate` that hands out, in split order, the registrations
    the engine's workers made (results arrive in any order and wait here for their turn)."""

    def __init__(self, stream: Iterator[tuple[int, Any]]) -> None:
        self._stream = stream
        self._ready: dict[int, Any] = {}
        self._next = 0
        self.seconds: list[float] = []

    def register(self, image, cloud, K, depth=None, **_protocol_kwargs):
        i, self._next = self._next, self._next + 1
        while i not in self._ready:
            j, res = next(self._stream)
            self._ready[j] = res
        res = self._ready.pop(i)
        if isinstance(res, WorkerLost):
            self.seconds.append(0.0)
            raise res
        if isinstance(res, tuple) and len(res) == 4 and res[0] == "error":
            _, name, message, is_m23d = res
            self.seconds.append(0.0)
            if is_m23d:  # the same type name and message as in this process: the same `reason`
                cls = getattr(_errors, name, None)
                if not (isinstance(cls, type) and issubclass(cls, M23DError)):
                    cls = type(name, (M23DError,), {})
                raise cls(message)
            raise RuntimeError(f"a worker failed on pair {i}: {name}: {message}")
        reg, seconds = res
        self.seconds.append(seconds)
        return reg


def evaluate_batch(
    metadata_path: str | os.PathLike,
    engine,
    out_json: str | os.PathLike | None = None,
    progress: bool = True,
    use_depth: bool = False,
    root: str | os.PathLike | None = None,
    metric_config=None,
    limit: int | None = None,
    every: int = 1,
    out_pairs: bool = True,
    protocol=None,
    depth_pose: bool = False,
    color_pose: bool = False,
    cloud_colors: bool = False,
):
    """:func:`m23d_infer.evaluate.evaluate` with the registrations made by ``engine``'s workers.

    The arguments are those of ``evaluate`` (the registrar is the one ``engine`` builds in each worker; with
    ``depth_pose``, ``color_pose`` or ``cloud_colors`` its spec must say so too, as ``m23d eval`` builds it).
    The workers register; this process reads each pair again and computes its metrics with
    ``evaluate``'s own code, in split order, so the report equals the sequential one (per-pair
    ``seconds`` are the workers' registration times; a pair whose worker died twice is a failed pair
    with the reason ``WorkerLost: ...``).
    """
    from m23d_infer.evaluate import checked_entries, evaluate
    from m23d_infer.metrics import MetricConfig

    t0 = time.perf_counter()
    entries, data_root = checked_entries(metadata_path, root, every, limit, out_json)
    engine.start()
    tasks = [
        (e, str(data_root), use_depth) if protocol is None else (e, str(data_root), use_depth, protocol)
        for e in entries
    ]
    replay = _OrderedReplay(engine.run("eval_pair", tasks))
    report = evaluate(
        metadata_path,
        replay,
        out_json=None,
        progress=progress,
        use_depth=use_depth,
        root=root,
        metric_config=metric_config or MetricConfig(),
        limit=limit,
        every=every,
        protocol=protocol,
        depth_pose=depth_pose,
        color_pose=color_pose,
        cloud_colors=cloud_colors,
    )
    for pair, seconds in zip(report.pairs, replay.seconds):
        pair.seconds = seconds
    report.model = engine.call("model_record")
    report.seconds = time.perf_counter() - t0
    if out_json is not None:
        report.write_json(out_json, pairs=out_pairs)
    return report
