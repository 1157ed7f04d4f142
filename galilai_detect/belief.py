"""Deprecated alias of :mod:`galilai_detect.galilai.belief` (moved in 0.2)."""

from galilai_detect.deprecation import alias_module

alias_module(__name__, "galilai_detect.galilai.belief")
