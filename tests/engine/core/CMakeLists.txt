# (tests for engine/core)
