_target_: gpreps.logging.TensorBoardLogger
subdir: tb
