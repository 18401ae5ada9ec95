"""Robot configurations and small data shipped with mjca (read through importlib.resources)."""
