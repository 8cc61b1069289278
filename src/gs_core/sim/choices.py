"""The simulator's names, importable without the simulator (the renderer, the scenes'
textures): what the CLI and rig_driver offer. gs_core.sim checks them against its own
(tests/test_sim.py: the scenes, the noise variants and the depth noise models)."""
SCENE_NAMES = ("room", "office", "workshop", "suite")
NOISE_NAMES = ("n1", "n2", "r1")
DEPTH_NOISE_NAMES = ("none", "n1", "kinect-disparity")
