"""physhmr.drivers: servo rigs (Dynamixel, CAN MIT motors) behind one safety layer, the OAK camera.

Start at :class:`physhmr.drivers.controller.RigController`; docs/hardware.md has the whole story
(and says plainly that a software e-stop is not an e-stop).
"""
