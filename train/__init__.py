"""m23d.train: the M23D training objective (circle losses, ID-MAE, SRLM) and the trainer.

    from m23d.train import TrainConfig, train
    train("data/metadata", "runs/small", config="small", train_cfg=TrainConfig(mask_strategy="srlm"))

Training-only modules (MAE branches, policy) are saved under the checkpoint's
``train_state["aux_model"]`` and never reach the exported ONNX graph.
"""

from m23d.train.config import MASK_STRATEGIES, RL_OBJECTIVES, TrainConfig

__all__ = ["MASK_STRATEGIES", "RL_OBJECTIVES", "TrainConfig", "train", "TrainResult", "M23DTrainModel"]


def __getattr__(name):  # lazy: `import m23d.train` stays cheap (no torch until needed)
    if name in ("train", "TrainResult"):
        from m23d.train import trainer

        return getattr(trainer, name)
    if name == "M23DTrainModel":
        from m23d.train.wrapper import M23DTrainModel

        return M23DTrainModel
    raise AttributeError(f"module 'm23d.train' has no attribute {name!r}")
