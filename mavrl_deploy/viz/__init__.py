"""What Foxglove needs to show a flight whole: the transform tree, the 3D scene, and the live view.

transforms.py  world -> body -> camera -> camera_depth_optical as foxglove.FrameTransforms (pure math)
scene.py       the world's obstacles, the take-off point and the goal as a foxglove.SceneUpdate
channels.py    adds /tf and /scene to a flight log (protobuf, the official foxglove schemas)
live.py        `--live`: every channel of the log, as written, on a Foxglove WebSocket
"""
