"""What a training run folder and a zoo folder hold, by file name (lirafusion/train.py writes a run,
`zoo.publish` copies it into the zoo). Torch-free, so reading a zoo or building a parser stays light.

    run folder: train.log, train_config.json, state.pt (resume), metrics.json (every validation),
                model.safetensors + model.json (the checkpoint, at the end)
    zoo folder: the checkpoint, train.log, train_config.json, val_metrics.json, val_history.json
"""

RUN_LOG = "train.log"  # every loss component per step, validations per epoch
RUN_CONFIG = "train_config.json"  # TrainConfig, DetectorConfig, data and device of the run
STATE_FILE = "state.pt"  # model and optimizer tensors, read with torch.load(weights_only=True)
HISTORY_FILE = "metrics.json"  # a list of ValidationResult, one per validated epoch
VAL_METRICS_FILE = "val_metrics.json"  # a zoo folder's final ValidationResult
VAL_HISTORY_FILE = "val_history.json"  # a zoo folder's copy of the run's history
