"""The figures layer: every figure is drawn from a results folder's saved numbers (run records and the
studies' JSON), never by running a model or importing a study."""
