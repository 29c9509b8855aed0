"""The simulator: the eye's 3-D truth behind the environment boundary (:class:`eyels.sim.env.EyeEnv`).

``env`` the Gymnasium environment ``EyeLS/Landing-v0``; ``robot`` the simulated RCM robot; ``light_probe`` the
light probe's kinematics and degenerate-light scenes; ``marks`` the surgeon's simulated hand marks; ``scoring`` the
metrics (docs/ARCHITECTURE.md) against the truth; ``oracle`` the privileged oracle perception (exact projections).
"""
