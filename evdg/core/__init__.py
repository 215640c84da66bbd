"""Foundation: what every layer above shares and nothing below needs.

Errors with one-line messages, box formats and IoU, the sensor
configurations (the paper's 14 and their validation), distributions over
sensor settings, and the command-line flag helper. No JAX here: a bad
command line is refused before JAX is imported.
"""
