"""The job domain: submission, the stage plans, the pipeline and sweep executor, the dispatcher, results tables."""
