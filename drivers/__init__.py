"""Device contracts (Camera, MotorBus), value types, errors and the backend registry.

Imports neither torch nor model/. Vendor SDKs are imported lazily inside their backend package.
"""
