"""Errors for bad model input: one line naming the file, the field and the problem."""


class ModelError(ValueError):
    def __init__(self, source, field, problem):
        self.source, self.field, self.problem = source, field, problem
        super().__init__(f"{source}: {field}: {problem}")
