"""Writing results back: value edits, generated via-point blocks, the output text."""
