"""The shadow program: the skill interface, statement binding and chaining, planned motions,
IK gradients, learned residuals and the task objectives."""
