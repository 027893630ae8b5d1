"""Running a scene (the shear loop, checkpoints, the run summary) and sweeps of scenes under MPI."""
