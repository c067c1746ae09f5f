"""Studies and benchmarks: `hmw bench`, the bus and timing studies, soaks, fuzzing."""
