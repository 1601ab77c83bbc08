"""An emulated DYNAMIXEL Protocol 2.0 servo bus on a pty (the WidowX 250's nine servos).

:mod:`.servo` holds one servo's control table and its rules, :mod:`.instructions` answers the
instruction packets of the whole chain, :mod:`.profile` is the servos' motion profile,
:mod:`.arm` couples the servos to the MuJoCo physics, :mod:`.wire` is the pty and the wire's
time, and :class:`~vote_ctrl.emulate.dynamixel.emulator.DxlEmulator` puts them together.
"""
