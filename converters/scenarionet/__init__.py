"""ScenarioNet "SD" importer: restricted unpickling and conversion to MD-NEX episodes."""
