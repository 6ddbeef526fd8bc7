"""m23d.data: the project's own data (no torch).

    synth/        synthetic RGB-D indoor scenes -> 7-Scenes raw layout (`m23d data synth`)
    prepare.py    7-Scenes layout -> fragments + pairs in the 2D3D-MATR metadata format (`m23d data prepare`)
    benchmark.py  the fixed-seed synth-v1 benchmark recipe (`m23d data synth-v1`)
    make_sample.py  the bundled examples/synth-sample pair (`m23d data sample`)

The runtime-side reader of the metadata is ``m23d_infer.dataset``.
"""
