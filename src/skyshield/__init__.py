"""SkyShield."""
