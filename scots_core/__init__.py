"""SCoTS core: pure science (numpy + torch + env packages). No HTTP, SQL or Ray in here."""

__version__ = "0.1.0"
