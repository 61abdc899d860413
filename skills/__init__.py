"""Built-in shadow skills, registered as default plugins."""
