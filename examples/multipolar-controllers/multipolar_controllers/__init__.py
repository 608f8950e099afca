"""Hand-written controllers, packaged as multipolar source plugins."""
