"""Console side of the link (numpy and pyserial only): protocol, encoders, coil, virtual console, recorder."""
