"""Lark grammars of the source languages, loaded as package data."""
