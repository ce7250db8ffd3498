"""Protocol version of the wire contracts.

The version is part of every key expression (``@v1``) and of every request and reply body, and the
daemon refuses a request whose ``protocol_version`` differs, so that an old client never has a new
daemon silently misread its fields.
"""

PROTOCOL_VERSION = 1
