<?xml version="1.0"?>
<!-- COMPONENT_INFORMATION (395) and COMPONENT_METADATA (397) as MAVLink's common.xml defines them
     (message_definitions/v1.0/common.xml at mavlink/mavlink 5bfd76d8, the revision PX4 v1.16 builds with).
     pymavlink's bundled dialects lack both; tests/test_stub_ftp.py generates a decoder from this file
     with pymavlink's mavgen, which derives the crc_extra from the field list. -->
<mavlink>
  <version>3</version>
  <dialect>0</dialect>
  <messages>
    <message id="395" name="COMPONENT_INFORMATION">
      <description>Component information message, which may be requested using MAV_CMD_REQUEST_MESSAGE.</description>
      <field type="uint32_t" name="time_boot_ms" units="ms">Timestamp (time since system boot).</field>
      <field type="uint32_t" name="general_metadata_file_crc">CRC32 of the general metadata file (general_metadata_uri).</field>
      <field type="char[100]" name="general_metadata_uri">MAVLink FTP URI for the general metadata file (COMP_METADATA_TYPE_GENERAL), which may be compressed with xz.</field>
      <field type="uint32_t" name="peripherals_metadata_file_crc">CRC32 of peripherals metadata file (peripherals_metadata_uri).</field>
      <field type="char[100]" name="peripherals_metadata_uri">(Optional) MAVLink FTP URI for the peripherals metadata file (COMP_METADATA_TYPE_PERIPHERALS), which may be compressed with xz.</field>
    </message>
    <message id="397" name="COMPONENT_METADATA">
      <description>Component metadata message, which may be requested using MAV_CMD_REQUEST_MESSAGE.</description>
      <field type="uint32_t" name="time_boot_ms" units="ms">Timestamp (time since system boot).</field>
      <field type="uint32_t" name="file_crc">CRC32 of the general metadata file.</field>
      <field type="char[100]" name="uri">MAVLink FTP URI for the general metadata file (COMP_METADATA_TYPE_GENERAL), which may be compressed with xz.</field>
    </message>
  </messages>
</mavlink>
