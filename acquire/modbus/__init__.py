"""Modbus RTU/TCP slaves polled through pymodbus (``adapter``) and a simulated slave on
pymodbus's own server (``simulated``)."""
