"""Tests of dvac.integrations (a package, so their module names cannot clash with other test folders)."""
