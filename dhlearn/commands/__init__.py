"""One module per ``dhlearn`` verb (discovered by :mod:`dhlearn.cli`)."""

# the order verbs are listed in `dhlearn --help`; unlisted ones follow alphabetically
ORDER = [
    "demo", "fk", "ik", "urdf", "calibrate", "train", "eval", "export", "deploy", "mcu", "mcu-sim", "ros-bridge",
]
