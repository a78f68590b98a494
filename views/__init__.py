"""Views: rerun recordings of vessels, simulations and sessions; report plots live in calib.report."""
