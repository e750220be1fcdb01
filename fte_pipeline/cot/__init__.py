"""Four-stage chain of thought (critical objects, explanation, meta-behaviour, trajectory): the ``cot`` stage, see docs/cot.md."""
