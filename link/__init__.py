"""The interface both nodes share: the CAN database, codecs, transports, the node runtime and
the shared constants. Importing it does nothing but import it."""
