"""Dynamic simulator: ground truth for the tests and the signal source of the fake sensors.

Modal superposition on the FE beam with a static correction for the truncated modes, vehicles with
axles moving over it, band-limited random dynamic axle loads, and sensor models.
"""
