_target_: gpreps.logging.NullLogger
