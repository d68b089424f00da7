"""The verbs: one module per verb (its operators, plan and apply), plus the registry (``registry``)."""
