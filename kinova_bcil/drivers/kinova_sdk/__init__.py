"""Kinova's Gen2 SDK reached through ctypes: the binding, the `kinova-usb` python-can bus (RS-485 pass-through) and
the high-level velocity API as a second arm face. `fake/` holds the project's own stand-in library for the tests.

Nothing here is Kinova's code: the declarations are written from the public facts in docs/hardware.md.
"""
