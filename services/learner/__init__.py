"""The learner: a thin process around a pure credit ledger, traced training ops, an evaluator and an outbox."""
