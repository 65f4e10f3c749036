"""SOAP 1.2 answer templates of the simulated Hikvision dome's ONVIF services.

The text keeps the structure of real Hikvision captures (shared/fixtures/onvif): the `env:`
envelope with Hikvision's namespace list, one `Profile_1` with a PTZConfiguration, services at
`/onvif/device_service`, `/onvif/Media` and `/onvif/PTZ`, `&amp;` in URIs. The functions here
only fill templates; `towerwatch.sim.onvif_server` decides what to answer and when to refuse.
"""

from __future__ import annotations

from collections.abc import Iterable
from datetime import datetime
from xml.sax.saxutils import escape, quoteattr

from towerwatch.devices import onvif_spaces as spaces
from towerwatch.devices.base import DeviceInfo, PTZPosition
from towerwatch.sim.ptz_model import SimPreset

SOAP12_NS = "http://www.w3.org/2003/05/soap-envelope"
DEVICE_NS = "http://www.onvif.org/ver10/device/wsdl"
MEDIA_NS = "http://www.onvif.org/ver10/media/wsdl"
PTZ_NS = "http://www.onvif.org/ver20/ptz/wsdl"

DEVICE_PATH = "/onvif/device_service"
MEDIA_PATH = "/onvif/Media"
PTZ_PATH = "/onvif/PTZ"
PROFILE_TOKEN = "Profile_1"

# Hikvision's envelope opening, namespace list as in the GetProfiles capture.
_NAMESPACES = {
    "env": SOAP12_NS,
    "soapenc": "http://www.w3.org/2003/05/soap-encoding",
    "xsi": "http://www.w3.org/2001/XMLSchema-instance",
    "xs": "http://www.w3.org/2001/XMLSchema",
    "tt": "http://www.onvif.org/ver10/schema",
    "tds": DEVICE_NS,
    "trt": MEDIA_NS,
    "timg": "http://www.onvif.org/ver20/imaging/wsdl",
    "tev": "http://www.onvif.org/ver10/events/wsdl",
    "tptz": PTZ_NS,
    "tan": "http://www.onvif.org/ver20/analytics/wsdl",
    "ter": "http://www.onvif.org/ver10/error",
    "tns1": "http://www.onvif.org/ver10/topics",
    "tnshik": "http://www.hikvision.com/2011/event/topics",
    "hikwsd": "http://www.onvifext.com/onvif/ext/ver10/wsdl",
    "hikxsd": "http://www.onvifext.com/onvif/ext/ver10/schema",
    "tr2": "http://www.onvif.org/ver20/media/wsdl",
}
ENVELOPE_OPEN = (
    '<?xml version="1.0" encoding="UTF-8"?>\n<env:Envelope '
    + " ".join(f'xmlns:{p}="{u}"' for p, u in _NAMESPACES.items())
    + "><env:Body>"
)
ENVELOPE_CLOSE = "</env:Body>\n</env:Envelope>\n"


def envelope(body: str) -> str:
    """The body wrapped in Hikvision's SOAP 1.2 envelope."""
    return ENVELOPE_OPEN + body + ENVELOPE_CLOSE


def fault(code: str, subcodes: tuple[str, ...], reason: str) -> str:
    """A SOAP 1.2 fault (code, ONVIF subcodes, reason) as a complete envelope."""
    inner = ""
    for sub in reversed(subcodes):
        inner = f"<env:Subcode><env:Value>{sub}</env:Value>{inner}</env:Subcode>"
    return (
        f"{ENVELOPE_OPEN}<env:Fault><env:Code><env:Value>{code}</env:Value>{inner}"
        f'</env:Code><env:Reason><env:Text xml:lang="en">{escape(reason)}</env:Text>'
        f"</env:Reason></env:Fault>{ENVELOPE_CLOSE}"
    )


def clamped(p: PTZPosition) -> PTZPosition:
    """A pose clamped to the ranges the generic spaces cover."""
    tilt = min(max(p.tilt_deg, spaces.TILT_MIN_DEG), spaces.TILT_MAX_DEG)
    return PTZPosition(p.pan_deg, tilt, min(max(p.zoom, spaces.ZOOM_MIN), spaces.ZOOM_MAX))


def _f6(v: float) -> str:
    return f"{v:.6f}"


def vector_xml(p: PTZPosition) -> str:
    """The PanTilt and Zoom elements of a pose in the generic position spaces."""
    x, y, z = spaces.generic_from_position(clamped(p))
    return (
        f'<tt:PanTilt x="{_f6(x)}" y="{_f6(y)}" space="{spaces.PANTILT_POSITION_SPACE}"/>\n'
        f'<tt:Zoom x="{_f6(z)}" space="{spaces.ZOOM_POSITION_SPACE}"/>\n'
    )


def media_uri(response: str, uri: str, timeout: str) -> str:
    """A GetStreamUri/GetSnapshotUri answer body (not yet in an envelope)."""
    return (
        f"<trt:{response}><trt:MediaUri><tt:Uri>{escape(uri)}</tt:Uri>\n"
        "<tt:InvalidAfterConnect>false</tt:InvalidAfterConnect>\n"
        "<tt:InvalidAfterReboot>false</tt:InvalidAfterReboot>\n"
        f"<tt:Timeout>{timeout}</tt:Timeout>\n</trt:MediaUri>\n</trt:{response}>\n"
    )


def _analytics_module(name: str, kind: str, sens: str, layout: str) -> str:
    return (
        f'<tt:AnalyticsModule Name="{name}" Type="{kind}"><tt:Parameters>'
        f'<tt:SimpleItem Name="Sensitivity" Value="{sens}"/>\n{layout}'
        "</tt:Parameters>\n</tt:AnalyticsModule>\n"
    )


def _transform(name: str, sx: str, sy: str, field: list[tuple[str, str]]) -> str:
    points = "".join(f'<tt:Point x="{x}" y="{y}"/>\n' for x, y in field)
    return (
        f'<tt:ElementItem Name="{name}"><tt:Transformation>'
        '<tt:Translate x="-1.000000" y="-1.000000"/>\n'
        f'<tt:Scale x="{sx}" y="{sy}"/>\n</tt:Transformation>\n</tt:ElementItem>\n'
        '<tt:ElementItem Name="Field"><tt:PolygonConfiguration><tt:Polygon>'
        f"{points}</tt:Polygon>\n</tt:PolygonConfiguration>\n</tt:ElementItem>\n"
    )


_SQUARE = [("0", "0"), ("0", "1000"), ("1000", "1000"), ("1000", "0")]
_PAL = [("0", "0"), ("0", "576"), ("704", "576"), ("704", "0")]
_ZERO = [("0", "0")] * 4
_GENERIC = "http://www.onvif.org/ver10/tptz"

# Profile_1 as the Hikvision capture has it (including the encoding="H265" attribute beside
# <tt:Encoding>H264), plus the PTZConfiguration a dome adds.
PROFILE_XML = (
    f'<trt:Profiles token="{PROFILE_TOKEN}" fixed="true"><tt:Name>mainStream</tt:Name>\n'
    '<tt:VideoSourceConfiguration token="VideoSourceToken"><tt:Name>VideoSourceConfig</tt:Name>\n'
    "<tt:UseCount>2</tt:UseCount>\n<tt:SourceToken>VideoSource_1</tt:SourceToken>\n"
    '<tt:Bounds x="0" y="0" width="1920" height="1080"></tt:Bounds>\n'
    "</tt:VideoSourceConfiguration>\n"
    '<tt:VideoEncoderConfiguration token="VideoEncoderToken_1" encoding="H265">'
    "<tt:Name>VideoEncoder_1</tt:Name>\n<tt:UseCount>1</tt:UseCount>\n"
    "<tt:Encoding>H264</tt:Encoding>\n<tt:Resolution><tt:Width>1920</tt:Width>\n"
    "<tt:Height>1080</tt:Height>\n</tt:Resolution>\n<tt:Quality>5.000000</tt:Quality>\n"
    "<tt:RateControl><tt:FrameRateLimit>10</tt:FrameRateLimit>\n"
    "<tt:EncodingInterval>1</tt:EncodingInterval>\n<tt:BitrateLimit>4096</tt:BitrateLimit>\n"
    "</tt:RateControl>\n<tt:H264><tt:GovLength>10</tt:GovLength>\n"
    "<tt:H264Profile>Main</tt:H264Profile>\n</tt:H264>\n"
    "<tt:Multicast><tt:Address><tt:Type>IPv4</tt:Type>\n"
    "<tt:IPv4Address>0.0.0.0</tt:IPv4Address>\n</tt:Address>\n<tt:Port>8860</tt:Port>\n"
    "<tt:TTL>128</tt:TTL>\n<tt:AutoStart>false</tt:AutoStart>\n</tt:Multicast>\n"
    "<tt:SessionTimeout>PT5S</tt:SessionTimeout>\n</tt:VideoEncoderConfiguration>\n"
    '<tt:VideoAnalyticsConfiguration token="VideoAnalyticsToken">'
    "<tt:Name>VideoAnalyticsName</tt:Name>\n<tt:UseCount>2</tt:UseCount>\n"
    "<tt:AnalyticsEngineConfiguration>"
    + _analytics_module(
        "MyCellMotionModule",
        "tt:CellMotionEngine",
        "80",
        '<tt:ElementItem Name="Layout"><tt:CellLayout Columns="22" Rows="18"><tt:Transformation>'
        '<tt:Translate x="-1.000000" y="-1.000000"/>\n<tt:Scale x="0.090909" y="0.111111"/>\n'
        "</tt:Transformation>\n</tt:CellLayout>\n</tt:ElementItem>\n",
    )
    + _analytics_module(
        "MyLineDetectorModule",
        "tt:LineDetectorEngine",
        "50",
        _transform("Layout", "0.002000", "0.002000", _SQUARE),
    )
    + _analytics_module(
        "MyFieldDetectorModule",
        "tt:FieldDetectorEngine",
        "50",
        _transform("Layout", "0.002000", "0.002000", _SQUARE),
    )
    + _analytics_module(
        "MyTamperDetecModule",
        "hikxsd:TamperEngine",
        "0",
        _transform("Transformation", "0.002841", "0.003472", _PAL),
    )
    + "</tt:AnalyticsEngineConfiguration>\n<tt:RuleEngineConfiguration>"
    '<tt:Rule Name="MyMotionDetectorRule" Type="tt:CellMotionDetector"><tt:Parameters>'
    '<tt:SimpleItem Name="MinCount" Value="5"/>\n'
    '<tt:SimpleItem Name="AlarmOnDelay" Value="1000"/>\n'
    '<tt:SimpleItem Name="AlarmOffDelay" Value="1000"/>\n'
    '<tt:SimpleItem Name="ActiveCells" Value="0P8A8A=="/>\n</tt:Parameters>\n</tt:Rule>\n'
    '<tt:Rule Name="MyTamperDetectorRule" Type="hikxsd:TamperDetector"><tt:Parameters>'
    '<tt:ElementItem Name="Field"><tt:PolygonConfiguration><tt:Polygon>'
    + "".join(f'<tt:Point x="{x}" y="{y}"/>\n' for x, y in _ZERO)
    + "</tt:Polygon>\n</tt:PolygonConfiguration>\n</tt:ElementItem>\n</tt:Parameters>\n"
    "</tt:Rule>\n</tt:RuleEngineConfiguration>\n</tt:VideoAnalyticsConfiguration>\n"
    '<tt:PTZConfiguration token="PTZToken"><tt:Name>PTZ</tt:Name>\n'
    "<tt:UseCount>1</tt:UseCount>\n<tt:NodeToken>PTZNODETOKEN</tt:NodeToken>\n"
    f"<tt:DefaultAbsolutePantTiltPositionSpace>{spaces.PANTILT_POSITION_SPACE}"
    "</tt:DefaultAbsolutePantTiltPositionSpace>\n"
    f"<tt:DefaultAbsoluteZoomPositionSpace>{spaces.ZOOM_POSITION_SPACE}"
    "</tt:DefaultAbsoluteZoomPositionSpace>\n"
    f"<tt:DefaultRelativePanTiltTranslationSpace>{_GENERIC}/PanTiltSpaces/"
    "TranslationGenericSpace</tt:DefaultRelativePanTiltTranslationSpace>\n"
    f"<tt:DefaultRelativeZoomTranslationSpace>{_GENERIC}/ZoomSpaces/TranslationGenericSpace"
    "</tt:DefaultRelativeZoomTranslationSpace>\n"
    f"<tt:DefaultContinuousPanTiltVelocitySpace>{_GENERIC}/PanTiltSpaces/VelocityGenericSpace"
    "</tt:DefaultContinuousPanTiltVelocitySpace>\n"
    f"<tt:DefaultContinuousZoomVelocitySpace>{_GENERIC}/ZoomSpaces/VelocityGenericSpace"
    "</tt:DefaultContinuousZoomVelocitySpace>\n"
    f'<tt:DefaultPTZSpeed><tt:PanTilt x="0.100000" y="0.100000" space="{_GENERIC}/PanTiltSpaces/'
    'GenericSpeedSpace"/>\n'
    f'<tt:Zoom x="1.000000" space="{_GENERIC}/ZoomSpaces/ZoomGenericSpeedSpace"/>\n'
    "</tt:DefaultPTZSpeed>\n<tt:DefaultPTZTimeout>PT300S</tt:DefaultPTZTimeout>\n"
    f"<tt:PanTiltLimits><tt:Range><tt:URI>{spaces.PANTILT_POSITION_SPACE}</tt:URI>\n"
    "<tt:XRange><tt:Min>-1.000000</tt:Min>\n<tt:Max>1.000000</tt:Max>\n</tt:XRange>\n"
    "<tt:YRange><tt:Min>-1.000000</tt:Min>\n<tt:Max>1.000000</tt:Max>\n</tt:YRange>\n"
    "</tt:Range>\n</tt:PanTiltLimits>\n"
    f"<tt:ZoomLimits><tt:Range><tt:URI>{spaces.ZOOM_POSITION_SPACE}</tt:URI>\n"
    "<tt:XRange><tt:Min>0.000000</tt:Min>\n<tt:Max>1.000000</tt:Max>\n</tt:XRange>\n"
    "</tt:Range>\n</tt:ZoomLimits>\n</tt:PTZConfiguration>\n"
    "<tt:Extension></tt:Extension>\n</trt:Profiles>\n"
)


def system_date_and_time(now: datetime) -> str:
    """The GetSystemDateAndTime answer for the camera clock reading `now`."""

    def stamp(tag: str) -> str:
        return (
            f"<tt:{tag}><tt:Time><tt:Hour>{now.hour}</tt:Hour>\n<tt:Minute>{now.minute}"
            f"</tt:Minute>\n<tt:Second>{now.second}</tt:Second>\n</tt:Time>\n<tt:Date>"
            f"<tt:Year>{now.year}</tt:Year>\n<tt:Month>{now.month}</tt:Month>\n<tt:Day>"
            f"{now.day}</tt:Day>\n</tt:Date>\n</tt:{tag}>\n"
        )

    return envelope(
        "<tds:GetSystemDateAndTimeResponse><tds:SystemDateAndTime>"
        "<tt:DateTimeType>Manual</tt:DateTimeType>\n"
        "<tt:DaylightSavings>false</tt:DaylightSavings>\n"
        "<tt:TimeZone><tt:TZ>CST-0:00:00</tt:TZ>\n</tt:TimeZone>\n"
        + stamp("UTCDateTime")
        + stamp("LocalDateTime")
        + "</tds:SystemDateAndTime>\n</tds:GetSystemDateAndTimeResponse>\n"
    )


def capability_parts(base_url: str) -> dict[str, str]:
    """The GetCapabilities sections by category, services under `base_url`."""
    return {
        "Device": (
            f"<tt:Device><tt:XAddr>{base_url}{DEVICE_PATH}</tt:XAddr>\n"
            "<tt:Network><tt:IPFilter>true</tt:IPFilter>\n"
            "<tt:ZeroConfiguration>true</tt:ZeroConfiguration>\n"
            "<tt:IPVersion6>true</tt:IPVersion6>\n<tt:DynDNS>true</tt:DynDNS>\n"
            "</tt:Network>\n<tt:System><tt:DiscoveryResolve>false</tt:DiscoveryResolve>\n"
            "<tt:DiscoveryBye>true</tt:DiscoveryBye>\n"
            "<tt:RemoteDiscovery>false</tt:RemoteDiscovery>\n"
            "<tt:SystemBackup>false</tt:SystemBackup>\n"
            "<tt:SystemLogging>true</tt:SystemLogging>\n"
            "<tt:FirmwareUpgrade>true</tt:FirmwareUpgrade>\n"
            "<tt:SupportedVersions><tt:Major>2</tt:Major>\n<tt:Minor>60</tt:Minor>\n"
            "</tt:SupportedVersions>\n</tt:System>\n<tt:IO><tt:InputConnectors>1"
            "</tt:InputConnectors>\n<tt:RelayOutputs>1</tt:RelayOutputs>\n</tt:IO>\n"
            "<tt:Security><tt:TLS1.1>false</tt:TLS1.1>\n<tt:TLS1.2>false</tt:TLS1.2>\n"
            "<tt:OnboardKeyGeneration>false</tt:OnboardKeyGeneration>\n"
            "<tt:AccessPolicyConfig>false</tt:AccessPolicyConfig>\n"
            "<tt:X.509Token>false</tt:X.509Token>\n<tt:SAMLToken>false</tt:SAMLToken>\n"
            "<tt:KerberosToken>false</tt:KerberosToken>\n<tt:RELToken>false</tt:RELToken>\n"
            "</tt:Security>\n</tt:Device>\n"
        ),
        "Media": (
            f"<tt:Media><tt:XAddr>{base_url}{MEDIA_PATH}</tt:XAddr>\n"
            "<tt:StreamingCapabilities><tt:RTPMulticast>true</tt:RTPMulticast>\n"
            "<tt:RTP_TCP>true</tt:RTP_TCP>\n<tt:RTP_RTSP_TCP>true</tt:RTP_RTSP_TCP>\n"
            "</tt:StreamingCapabilities>\n</tt:Media>\n"
        ),
        "PTZ": f"<tt:PTZ><tt:XAddr>{base_url}{PTZ_PATH}</tt:XAddr>\n</tt:PTZ>\n",
    }


def capabilities(chosen: Iterable[str]) -> str:
    """The GetCapabilities answer holding the `chosen` sections."""
    return envelope(
        "<tds:GetCapabilitiesResponse><tds:Capabilities>"
        + "".join(chosen)
        + "</tds:Capabilities>\n</tds:GetCapabilitiesResponse>\n"
    )


def services(base_url: str) -> str:
    """The GetServices answer: device, media and PTZ services under `base_url`."""
    entries = [
        (DEVICE_NS, DEVICE_PATH, 17, 12),
        (MEDIA_NS, MEDIA_PATH, 17, 12),
        (PTZ_NS, PTZ_PATH, 17, 12),
    ]
    return envelope(
        "<tds:GetServicesResponse>"
        + "".join(
            f"<tds:Service><tds:Namespace>{ns}</tds:Namespace>\n<tds:XAddr>{base_url}"
            f"{path}</tds:XAddr>\n<tds:Version><tt:Major>{major}</tt:Major>\n<tt:Minor>"
            f"{minor}</tt:Minor>\n</tds:Version>\n</tds:Service>\n"
            for ns, path, major, minor in entries
        )
        + "</tds:GetServicesResponse>\n"
    )


def device_information(d: DeviceInfo) -> str:
    """The GetDeviceInformation answer for `d`."""
    return envelope(
        "<tds:GetDeviceInformationResponse>"
        f"<tds:Manufacturer>{escape(d.manufacturer)}</tds:Manufacturer>\n"
        f"<tds:Model>{escape(d.model)}</tds:Model>\n"
        f"<tds:FirmwareVersion>{escape(d.firmware)}</tds:FirmwareVersion>\n"
        f"<tds:SerialNumber>{escape(d.serial)}</tds:SerialNumber>\n"
        f"<tds:HardwareId>{escape(d.hardware_id)}</tds:HardwareId>\n"
        "</tds:GetDeviceInformationResponse>\n"
    )


def presets(stored: Iterable[SimPreset]) -> str:
    """The GetPresets answer listing the `stored` presets."""
    items = "".join(
        f"<tptz:Preset token={quoteattr(p.id)}><tt:Name>{escape(p.name)}</tt:Name>\n"
        f"<tt:PTZPosition>{vector_xml(p.position)}</tt:PTZPosition>\n</tptz:Preset>\n"
        for p in stored
    )
    return envelope(f"<tptz:GetPresetsResponse>{items}</tptz:GetPresetsResponse>\n")


def status(position: PTZPosition, state: str, utc: str) -> str:
    """The GetStatus answer: `position`, MoveStatus `state` for pan/tilt and zoom, UtcTime."""
    return envelope(
        "<tptz:GetStatusResponse><tptz:PTZStatus><tt:Position>"
        f"{vector_xml(position)}</tt:Position>\n"
        f"<tt:MoveStatus><tt:PanTilt>{state}</tt:PanTilt>\n<tt:Zoom>{state}</tt:Zoom>\n"
        f"</tt:MoveStatus>\n<tt:UtcTime>{utc}</tt:UtcTime>\n"
        "</tptz:PTZStatus>\n</tptz:GetStatusResponse>\n"
    )
