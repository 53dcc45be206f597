"""Grippers: a CiA 402 node through `canopen` (``cia402``) and one switched by a tool output (``tool_do``)."""
