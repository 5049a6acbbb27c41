"""Candidate poses (§3.6) and the searches over them."""
