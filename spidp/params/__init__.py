"""Which numbers of a program are parameters, and which of them may change: call signatures,
the parameter finder, annotations and the config file."""
