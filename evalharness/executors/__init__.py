"""Where trials run. `local` (a process pool on this machine) is the default."""
