"""The real rig behind the runner: the UR10e, the D435i and the SpaceMouse composed into one TrialBackend, the
extrinsic calibration, the safety read-back and the camera replay. Imports the device adapters lazily."""
