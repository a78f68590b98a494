"""The haptic link, shared by both ends: wire protocol (``protocol``), transports (``transport``), key files
(``keys``), the console profile (``profile``) and the host's session logic as a pure object (``session``).
numpy-only like runtime/ and hardware/ (pyserial for serial lines), and below both: importing it imports neither
(``ConsoleProfile.load`` reads its file with core/jsonio.py's strict reader)."""
