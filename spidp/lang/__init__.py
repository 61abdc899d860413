"""Source texts, the program IR, diagnostics, number styles and span edits: what every other
layer builds on. Nothing here imports torch."""
