"""Running a controller on devices: the runner, the safety supervisor, and what they report."""
