_target_: gpreps.loggers.NullLogger
