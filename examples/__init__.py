"""Worked examples of the README's guides: a problem of your own and a policy of your own."""
