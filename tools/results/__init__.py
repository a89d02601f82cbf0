"""The generated blocks of README.md and docs/*.md (`make results`): tables and console
blocks rendered from committed files only. Not part of the decamp package."""
