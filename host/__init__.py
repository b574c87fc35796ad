"""PhenoRig host: recorder and reconstruction pipelines."""
