"""The haptic link, shared by both ends: wire protocol (``protocol``), transports (``transport``), key files
(``keys``), the console profile (``profile``) and the host's session logic as a pure object (``session``).
numpy-free and standard library only (pyserial for serial lines)."""
