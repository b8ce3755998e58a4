"""Helpers the tests share: processes that play vehicles, radios and swarms, and strategies."""
