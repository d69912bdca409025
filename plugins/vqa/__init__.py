"""Question answerers for ``omnimap ask`` (the VisualQuestionAnswerer stage)."""
