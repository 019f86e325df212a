"""Test and bench tooling (fault injectors, the fault matrix, network namespaces, controller interop).

Used by test/ and bench/, never by a run: nothing outside this folder imports it."""
