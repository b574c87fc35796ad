"""PhenoRig on-board agent."""
