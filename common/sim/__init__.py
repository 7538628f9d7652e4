"""The fake robot: a 2D simulator of the paper's two tasks, their scenarios and experts."""
