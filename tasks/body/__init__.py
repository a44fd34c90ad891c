"""The parametric body: a typed wrapper over anny (MakeHuman-based), built once per worker.

Frame: metres, Z up, the body's front is -Y and its left +X; the rest pose puts the pelvis
(the root bone's head) at the origin with the feet near z = -0.8 m.
"""
