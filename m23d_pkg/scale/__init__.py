"""m23d.scale: run the batch loops of :mod:`m23d_infer.batch` on Ray (``pip install 'm23d[scale]'``).

from m23d.scale import RayEngine
from m23d_infer.batch import RegistrarSpec, read_manifest, register_batch
with RayEngine(RegistrarSpec(), workers=4) as engine:            # a local Ray instance, 4 actors
    register_batch(read_manifest("frames.csv"), "results.jsonl", engine)
with RayEngine(RegistrarSpec(), address="ray://head:10001") as engine:   # an existing cluster
    ...
"""

from m23d.scale.ray_engine import RayEngine, local_cores, plan_threads

__all__ = ["RayEngine", "local_cores", "plan_threads"]
