"""Names and layouts of the ONNX matcher graph's inputs and outputs.

The export (``m23d.export``) and the runtime (``m23d_infer.graph``) both take
their names from here.

Inputs (S = number of point stages, 4 by default; N_i points at stage i):
    image            float32 (1, 1, H, W)  grey in [0, 1] minus the image's own mean
    points_i         float32 (N_i, 3)      stage-i points, cloud frame (m), i = 0..S-1
    neighbors_i      int64   (N_i, K_i)    radius neighbours in stage i, padded with N_i
    subsampling_i    int64   (N_i+1, K_i)  stage-(i+1) queries into stage i, padded with N_i, i = 0..S-2
    upsampling_i     int64   (N_i, K_i+1)  stage-i queries into stage i+1, padded with N_i+1, i = 0..S-2

Outputs (all L2-normalised along the last / channel axis):
    img_coarse       float32 (M, Dc)       image node descriptors; levels concatenated
                                            finest first, each level row-major
    img_fine         float32 (1, Df, H/s, W/s)  fine map at every s-th pixel (s = pixel_stride);
                                            entry (y, x) is pixel (u, v) = (s*x, s*y)
    pcd_coarse       float32 (N_S-1, Dc)   point node (last-stage point) descriptors
    pcd_fine         float32 (N_0, Df)     stage-0 point descriptors
"""

from __future__ import annotations

OUTPUT_NAMES = ("img_coarse", "img_fine", "pcd_coarse", "pcd_fine")


def input_names(num_stages: int) -> list[str]:
    """Graph input names in positional order (the order of Matcher.forward's arguments)."""
    names = ["image"]
    names += [f"points_{i}" for i in range(num_stages)]
    names += [f"neighbors_{i}" for i in range(num_stages)]
    names += [f"subsampling_{i}" for i in range(num_stages - 1)]
    names += [f"upsampling_{i}" for i in range(num_stages - 1)]
    return names


# Metadata keys written by the export and read by the runtime.
META_FORMAT = "m23d_format_version"
META_CONFIG = "m23d_config"
META_NEIGHBOR_LIMITS = "m23d_neighbor_limits"
META_PROVENANCE = "m23d_provenance"
