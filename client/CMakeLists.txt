# filled by later steps
