"""Reading and writing the files stages exchange: logs, tables, JSON documents and their contracts."""
