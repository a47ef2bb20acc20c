"""Export of designed controllers to IEC 61131-3 Structured Text and C99."""
