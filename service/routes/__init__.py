"""Thin routers: parse, call the runtime, answer."""
