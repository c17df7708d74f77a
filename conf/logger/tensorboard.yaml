_target_: gpreps.loggers.TensorBoardLogger
subdir: tb
