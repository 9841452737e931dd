//! Wire types of the MADRPC sample protocol.
