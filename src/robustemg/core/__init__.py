"""The project's base layer: helpers every other subpackage may use (it imports none of them)."""
